"""The load harness end to end, tiny: 2 real clients, ~2.5 s, real server; no timing asserts."""

from __future__ import annotations

import math

from bench.load import markdown, run_step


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
