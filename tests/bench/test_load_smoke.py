"""The load harness end to end, tiny: 2 real clients, ~2.5 s, real server; no timing asserts."""

from __future__ import annotations

import math
import os

import pytest

from bench.load import (
    boundary,
    generator_count,
    helper_env,
    latency_cdf,
    markdown,
    message_map,
    phases,
    run_step,
    server_environ,
)
from training.corpus import REPO_ROOT


@pytest.mark.soak
def test_two_clients_produce_a_clean_row() -> None:
    row = run_step(n=2, chunk_ms=100, seconds=2.5, warmup=0.5, generators=2)
    assert row["errors"] == 0, row["error_examples"]
    assert row["frames_received"] > 0
    # the exact chunk → frames map predicts every frame the server sends
    assert row["missing"] == 0, (row["frames_received"], row["frames_expected"])
    assert row["dropped"] == 0
    assert row["latency_samples"] > 0
    assert math.isfinite(row["cpu_ms_per_audio_s"])
    assert "| 100 ms | 2 |" in markdown([row])


@pytest.mark.soak
def test_the_null_engine_row_predicts_every_frame_too() -> None:
    """The do-nothing engine (transport only) goes through the same harness, here with
    clients that ask for mouths messages."""
    row = run_step(
        n=2, chunk_ms=100, seconds=2.5, warmup=0.5, generators=2, engine="null", mouths=True
    )
    assert row["engine"] == "null" and row["mouths"], row
    assert row["errors"] == 0, row["error_examples"]
    assert row["frames_received"] > 0 and row["missing"] == 0
    assert row["generators"] == 2 and math.isfinite(row["generator_lag_p99_ms"])
    assert row["generator_loop"] == ["uvloop"]  # the test extra installs it
    assert "| null (mouths) | 100 ms | 2 |" in markdown([row])


def test_children_environments(monkeypatch: pytest.MonkeyPatch) -> None:
    """The server gets no LIPSTREAM_* of ours (it would read them as its config and
    refuse unknown ones); the generators keep them (LIPSTREAM_NATURAL_DATA reaches
    training.corpus)."""
    monkeypatch.setenv("LIPSTREAM_NATURAL_DATA", "/somewhere/natural")
    monkeypatch.setenv("LIPSTREAM_AUTH_SECRET", "x" * 20)
    srv = server_environ(50, {"LIPSTREAM_SERVER_BATCH_WINDOW_MS": "5"})
    assert sorted(k for k in srv if k.startswith("LIPSTREAM_")) == [
        "LIPSTREAM_LIMITS_MAX_SESSIONS",
        "LIPSTREAM_LIMITS_MAX_SESSIONS_PER_CLIENT",
        "LIPSTREAM_SERVER_BATCH_WINDOW_MS",
    ]
    gen = helper_env()
    assert gen["LIPSTREAM_NATURAL_DATA"] == "/somewhere/natural"
    for env in (srv, gen):  # this checkout's bench and lipstream come first
        first = env["PYTHONPATH"].split(os.pathsep)[:2]
        assert first == [str(REPO_ROOT), str(REPO_ROOT / "service")]


def test_message_map_of_mouth_and_mouths() -> None:
    counts, flush = [0, 2, 3, 0, 1], 2
    # one message per frame: the last frame of a chunk completes it
    assert message_map(counts, flush, False) == (
        [-1, 1, -1, -1, 2, 4, -1, -1],
        [1] * 8,
    )
    # one message per chunk that decides frames, then the flush
    assert message_map(counts, flush, True) == ([1, 2, 4, -1], [2, 3, 1, 2])


def test_phases_buckets_generators_and_boundaries() -> None:
    p = phases(500, 100, seed=7)
    assert p == phases(500, 100, seed=7) and p != phases(500, 100, seed=8)
    assert all(0.0 <= x < 0.1 for x in p) and max(p) - min(p) > 0.09
    cdf = latency_cdf([5.0, 19.5, 20.0, 20.5, 300.0])
    assert (cdf["<=19"], cdf["<=20"], cdf["<=21"], cdf["<=1000"]) == (0.2, 0.6, 0.8, 1.0)
    assert [generator_count(n, 0) for n in (1, 5, 100, 201, 1000)] == [1, 2, 2, 3, 10]
    assert generator_count(50, 8) == 8
    ok = {"valid": True, "pass": True}
    rows = [{**ok, "clients": 10}, {**ok, "clients": 20}, {**ok, "clients": 40, "pass": False}]
    assert boundary(rows) == (20, False)
    assert boundary(rows[:2]) == (20, True)  # never failed: a lower bound
    assert boundary([rows[0], {**rows[1], "valid": False}]) == (10, True)  # generator-bound
