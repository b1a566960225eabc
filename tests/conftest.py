"""Shared fixtures: real speech for the tests (espeak-ng, and one natural file); the
suite's deadlines (pytest-timeout's limit scaled as every other wait, see ``harness``)."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

# One OpenBLAS thread in every process of the suite (its workers and every child they
# start: servers, CLI runs, the training run), set before numpy loads OpenBLAS here. The
# suite runs its workers in parallel on every core already; OpenBLAS's own threads then
# only compete with them, and its idle threads spin: `bench.train_visemes --tiny` (4000
# Adam steps on 287 frames) took 30.6 CPU-seconds with the default 2 threads against
# 6.6 s with 1, the same model; the whole suite ≈ 80 CPU-seconds less (bench/RESULTS.md,
# "Test suite duration"). A value set by the caller is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import pytest

import harness
from harness import espeak_wav
from lipstream.wavfile import read_wav

DATA = Path(__file__).parent / "data"

SENTENCES = {
    "en": "Bob made a map of the bay. Please, pass me the paper plates.",
    "en2": "My mother bought a bag of apples, and a pumpkin pie.",
}


def pytest_configure(config: pytest.Config) -> None:
    if not config.pluginmanager.hasplugin("timeout"):
        raise pytest.UsageError("pytest-timeout is required: pip install -e '.[test]'")


def workers_for(cores: int) -> int:
    """How many pytest-xdist workers ``-n auto`` (pyproject.toml's addopts) starts on
    ``cores`` usable cores: two per core, from 2 to 8. About half of a worker's time in
    this suite is waiting (Redis outages, request deadlines, audio streamed in real time,
    servers and browsers starting), so one worker per core leaves the cores idle that
    long; on 2 cores 4 workers ran the suite in 303–342 s against 347 s for 2, with the
    machine shared (bench/RESULTS.md, "Test suite duration")."""
    return max(2, min(8, 2 * cores))


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: :func:`workers_for` the cores this process may run on, unless
    PYTEST_XDIST_AUTO_NUM_WORKERS (pytest-xdist's own setting) says how many."""
    given = os.environ.get("PYTEST_XDIST_AUTO_NUM_WORKERS")
    if given:
        return int(given)
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return workers_for(cores)


def pytest_sessionstart(session: pytest.Session) -> None:
    """Compile the engine's numba kernels into their cache once, before any test (and
    before pytest-xdist starts its workers, in the main process only): on a fresh clone
    the first test of each worker, and each ``lipstream serve`` started meanwhile, would
    otherwise compile them at the same time. Tests of a cold start use caches of their
    own (``NUMBA_CACHE_DIR`` in a temporary directory). With the cache full this only
    reads numba's cache index. A failure here is left to the tests to show."""
    if hasattr(session.config, "workerinput"):
        return  # an xdist worker: the main process did it
    from lipstream.server import warmup

    with contextlib.suppress(Exception):
        warmup.fill_cache()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Scale the suite-wide timeout (``timeout`` in pyproject.toml) by the deadline scale,
    unless ``--timeout`` was given; a test's own ``@pytest.mark.timeout`` is scaled too."""
    if harness.SCALE == 1 or config.getoption("timeout", None) is not None:
        return
    base = float(config.getini("timeout"))
    for item in items:
        own = item.get_closest_marker("timeout")
        seconds = float(own.args[0]) if own is not None and own.args else base
        item.add_marker(pytest.mark.timeout(harness.deadline(seconds)), append=False)


@pytest.fixture(scope="session")
def speech_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return espeak_wav(tmp_path_factory.mktemp("speech"), SENTENCES["en"])


@pytest.fixture(scope="session")
def speech(speech_path: Path) -> tuple[np.ndarray, int]:
    return read_wav(speech_path)


@pytest.fixture(scope="session")
def female_speech(tmp_path_factory: pytest.TempPathFactory) -> tuple[np.ndarray, int]:
    return read_wav(espeak_wav(tmp_path_factory.mktemp("f"), SENTENCES["en2"], "en-us+f3"))


@pytest.fixture(scope="session")
def natural_speech() -> tuple[np.ndarray, int]:
    return read_wav(DATA / "mfa_michael.wav")


@pytest.fixture(scope="session")
def ee_oo(tmp_path_factory: pytest.TempPathFactory) -> tuple[np.ndarray, int, int]:
    """Spread vowels, then rounded ones, in one stream (espeak-ng): the samples, the rate
    and where the rounded words start."""
    tmp = tmp_path_factory.mktemp("ee_oo")
    ee, sr = read_wav(espeak_wav(tmp, "see, we, key, tea, me, bee, he, knee"))
    oo, _ = read_wav(espeak_wav(tmp, "two, who, coo, do, moo, shoe, you, new"))
    return np.concatenate([ee, oo]), sr, ee.size
