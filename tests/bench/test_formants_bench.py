"""bench/formants.py runs end to end on one short synthetic vowel and agrees with Praat."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("parselmouth")

from bench import formants


def test_one_vowel_small_error_against_praat_and_truth() -> None:
    sr = 16000
    f1_true, f2_true = 700.0, 1200.0
    x = formants.synth_vowel((f1_true, f2_true, 2500.0), 120.0, sr, seconds=0.4)
    ev = formants.evaluate_signal(x, sr, [(0.05, 0.35)], "male")
    assert ev.frames.size >= 25  # 30 frames in the vowel, all voiced
    assert ev.ceiling == 5000.0
    order, cutoff = formants.DEFAULT
    e1, e2 = formants.rel_errors(ev, cutoff, order)
    s = formants.summarise(e1, e2)
    assert s["miss"] == 0.0
    assert s["f1"] < 0.10 and s["f2"] < 0.10
    f1, f2 = formants.ours(ev, cutoff, order)
    assert abs(np.median(f1) / f1_true - 1) < 0.10
    assert abs(np.median(f2) / f2_true - 1) < 0.10


def test_frames_outside_vowels_are_not_evaluated() -> None:
    sr = 16000
    x = np.concatenate(
        [np.zeros(sr // 5), formants.synth_vowel((500.0, 1500.0, 2500.0), 120.0, sr)]
    )
    ev = formants.evaluate_signal(x, sr, [(0.3, 0.5)], "unknown")
    t = ev.frames * 0.01
    assert ev.frames.size > 0 and t.min() >= 0.3 and t.max() < 0.5
    assert ev.ceiling == 5000.0  # decided from Praat's pitch (120 Hz < 165 Hz)
