"""How pytest runs this suite (pyproject.toml's [tool.pytest.ini_options]): the README's
test command runs every test, the marked ``soak`` ones included."""

from __future__ import annotations

import os
import shlex
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def ini() -> dict[str, object]:
    doc = tomllib.loads((ROOT / "pyproject.toml").read_text())
    options: dict[str, object] = doc["tool"]["pytest"]["ini_options"]
    return options


def test_the_test_command_selects_every_test() -> None:
    """Markers only ever narrow a run on request (``-m 'not soak'``): no ``-m``, ``-k``
    or ``--deselect`` in addopts, so CI and the README command run the soak tests too."""
    args = shlex.split(str(ini()["addopts"]))
    chosen = [a for a in args if a.split("=")[0] in ("-m", "-k", "--deselect", "--ignore")]
    assert not chosen, args
    assert "--strict-markers" in args  # a misspelt marker is an error, not a new marker


def test_soak_is_a_registered_marker() -> None:
    markers = [str(m).split(":")[0] for m in ini()["markers"]]  # type: ignore[attr-defined]
    assert "soak" in markers


def test_every_process_of_the_suite_runs_one_blas_thread() -> None:
    """tests/conftest.py sets OPENBLAS_NUM_THREADS (unless the caller did) before numpy
    loads OpenBLAS: this worker's BLAS has that many threads, and the children it starts
    inherit the variable."""
    from threadpoolctl import threadpool_info

    want = int(os.environ["OPENBLAS_NUM_THREADS"])
    blas = [p for p in threadpool_info() if p["internal_api"] == "openblas"]
    assert blas and all(p["num_threads"] == want for p in blas), blas


def test_auto_starts_two_workers_per_core_from_2_to_8(
    request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch
) -> None:
    """addopts asks for ``-n auto``; tests/conftest.py's hook answers it: 4 workers on
    the 2 cores CI has, never fewer than 2 or more than 8, and
    PYTEST_XDIST_AUTO_NUM_WORKERS still decides when set."""
    args = shlex.split(str(ini()["addopts"]))
    assert args[args.index("-n") + 1] == "auto", args
    hook = request.config.hook.pytest_xdist_auto_num_workers
    monkeypatch.delenv("PYTEST_XDIST_AUTO_NUM_WORKERS", raising=False)
    got = {}
    for cores in (1, 2, 3, 4, 16):
        monkeypatch.setattr(os, "sched_getaffinity", lambda _pid, n=cores: set(range(n)))
        got[cores] = hook(config=request.config)
    assert got == {1: 2, 2: 4, 3: 6, 4: 8, 16: 8}, got
    monkeypatch.setenv("PYTEST_XDIST_AUTO_NUM_WORKERS", "3")
    assert hook(config=request.config) == 3
