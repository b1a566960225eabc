"""Metrics on hand-made tracks whose right answer is known."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from bench import metrics
from training.corpus import Utterance, make_phones

FPS = 24
T = 1 / FPS

# 0.0-0.5 SIL | 0.5-0.6 B | 0.6-0.8 AA | 0.8-0.9 M | 0.9-1.1 IY | 1.1-1.12 P (20 ms, < 1 frame)
# 1.12-1.3 AE | 1.3-1.8 SIL
PHONES = [
    (0.0, 0.5, "SIL"),
    (0.5, 0.6, "B"),
    (0.6, 0.8, "AA1"),
    (0.8, 0.9, "M"),
    (0.9, 1.1, "IY1"),
    (1.1, 1.12, "P"),
    (1.12, 1.3, "AE1"),
    (1.3, 1.8, "SIL"),
]


def utt(phones: list[tuple[float, float, str]] = PHONES) -> Utterance:
    return Utterance(
        "t", Path("/nonexistent.wav"), "en", "male", "v", "natural", make_phones(phones, "arpabet")
    )


def track(fn: Any, n: int = int(1.8 * FPS)) -> list[dict[str, Any]]:
    out = []
    for i in range(n):
        t = i / FPS
        key, lip = fn(t)
        out.append({"frame": i, "time": t, "key": key, "lip_height": lip})
    return out


def label_at(t: float) -> str:
    for a, b, lab in PHONES:
        if a <= t < b:
            return lab
    return "SIL"


def oracle(t: float) -> tuple[int, float]:
    """Closed on bilabials/silence, open (2) on open vowels, 1 elsewhere."""
    lab = label_at(t)
    # the 20 ms P has no frame inside it: the metric widens it to one frame around 1.11 s
    if lab in ("SIL", "B", "M", "P") or abs(t - 1.11) < T / 2:
        return 0, 0.0
    if lab in ("AA1", "AE1"):
        return 2, 1.0
    return 1, 0.3


def test_oracle_track_scores_full_marks() -> None:
    s = metrics.score_utterance(track(oracle), utt(), FPS).summary()
    assert s["closure_events"] == 3
    assert s["closure_recall"] == 1.0
    assert s["silence_closed"] == 1.0
    assert s["open_vowel_reach"] == 1.0
    assert s["r_lip"] is not None and s["r_lip"] > 0.9
    assert s["r_key"] is not None and s["r_key"] > 0.9
    assert s["lag_ms_lip"] is not None and abs(s["lag_ms_lip"]) <= 20


def test_never_closed_scores_zero() -> None:
    s = metrics.score_utterance(track(lambda t: (2, 1.0)), utt(), FPS).summary()
    assert s["closure_recall"] == 0.0
    assert s["silence_closed"] == 0.0
    assert s["open_vowel_reach"] == 1.0
    assert s["r_key"] is None  # constant output: correlation undefined, not 0
    assert s["changes_per_s"] == 0.0
    assert s["motionless_share"] == 1.0


def test_short_phone_widened_to_one_frame() -> None:
    # closed only in the frame nearest the 20 ms P -> only that one closure is recalled
    def fn(t: float) -> tuple[int, float]:
        return (0, 0.0) if abs(t - 1.11) < T / 2 else (1, 0.5)

    hits, events = metrics.closure_recall(track(fn), utt().phones, FPS)
    assert (hits, events) == (1, 3)


def test_consecutive_bilabials_are_one_closure() -> None:
    phones = [(0.0, 0.3, "AA1"), (0.3, 0.35, "M"), (0.35, 0.42, "B"), (0.42, 0.8, "AA1")]
    u = utt(phones)
    assert metrics.merge_runs(u.phones, "is_bilabial") == [(0.3, 0.42)]
    fr = track(lambda t: (0, 0.0) if 0.40 <= t < 0.42 else (2, 1.0), n=int(0.8 * FPS))
    assert metrics.closure_recall(fr, u.phones, FPS) == (1, 1)


def test_silence_trim_and_min_pause() -> None:
    # closed everywhere except the first/last 50 ms of the pauses: still 100 %
    def fn(t: float) -> tuple[int, float]:
        edge = (0.0 <= t < 0.05) or (0.45 <= t < 0.5) or (1.3 <= t < 1.35)
        return (1, 0.5) if edge else (0, 0.0)

    closed, total = metrics.silence_closed(track(fn), utt().phones)
    assert total > 0 and closed == total
    # a 250 ms pause does not count
    short = [(0.0, 0.4, "AA1"), (0.4, 0.65, "SIL"), (0.65, 1.0, "AA1")]
    assert metrics.silence_closed(track(lambda t: (2, 1.0), 24), utt(short).phones) == (0, 0)


def test_lag_recovers_a_known_delay() -> None:
    def late(t: float) -> tuple[int, float]:
        return oracle(t - 0.1)

    s = metrics.score_utterance(track(late), utt(), FPS).summary()
    assert s["lag_ms_lip"] == pytest.approx(100, abs=20)


def test_changes_and_holds() -> None:
    # alternate 1/2 every frame in speech -> 1 change per frame in speech, no holds in speech
    def fn(t: float) -> tuple[int, float]:
        if label_at(t) == "SIL":
            return 0, 0.0
        return 1 + (round(t * FPS) % 2), 0.5

    fr = track(fn)
    changes, speech, motionless = metrics.motion(fr, utt().phones, FPS)
    assert speech > 0
    assert changes == speech
    assert motionless == 0
    s = metrics.score_utterance(fr, utt(), FPS).summary()
    assert s["changes_per_s"] == pytest.approx(FPS)


def test_viseme_accuracy_and_confusion() -> None:
    truth = {
        "SIL": "silent",
        "B": "closed",
        "M": "closed",
        "P": "closed",
        "AA1": "neutral",
        "AE1": "strongly_spread",
        "IY1": "spread",
    }
    fr = track(oracle)
    for f in fr:
        f["viseme"] = truth[label_at(f["time"])]
    s = metrics.score_utterance(fr, utt(), FPS)
    assert s.summary()["viseme_accuracy"] == 1.0
    for f in fr:
        f["viseme"] = "neutral"
    s = metrics.score_utterance(fr, utt(), FPS)
    n_neutral = sum(1 for f in fr if label_at(f["time"]) == "AA1")
    assert s.summary()["viseme_accuracy"] == pytest.approx(n_neutral / len(fr))
    assert s.viseme_confusion["closed"]["neutral"] > 0


def test_aggregate_is_micro_over_events() -> None:
    a = metrics.score_utterance(track(oracle), utt(), FPS)
    b = metrics.score_utterance(track(lambda t: (2, 1.0)), utt(), FPS)
    agg = metrics.aggregate([a, b]).summary()
    assert agg["closure_recall"] == pytest.approx(0.5)
    assert agg["utterances"] == 2


def test_noise_is_excluded_from_truth() -> None:
    phones = [(0.0, 0.3, "AA1"), (0.3, 0.6, "spn"), (0.6, 0.9, "IY1")]
    _grid, curve = metrics.truth_curve(utt(phones).phones)
    assert math.isnan(curve[450])
    assert curve[100] == pytest.approx(1.0)
    assert curve[800] == pytest.approx(0.3)
