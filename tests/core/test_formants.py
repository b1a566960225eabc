"""Synthetic vowels with known formants give the right F1/F2 (and pitch)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import lfilter

from lipstream.core.formants import analyse, levinson
from lipstream.core.pcm import Framer


def vowel(f1: float, f2: float, f0: float, sr: int, dur: float = 0.5) -> np.ndarray:
    """Impulse train through a glottal low-pass and a cascade of resonators."""
    n = int(sr * dur)
    x = np.zeros(n)
    x[:: round(sr / f0)] = 1.0
    x = lfilter([1.0], [1.0, -1.9, 0.9025], x)
    for f, bw in [(f1, 80.0), (f2, 100.0), (2800.0, 150.0), (3500.0, 200.0)]:
        r = np.exp(-np.pi * bw / sr)
        th = 2 * np.pi * f / sr
        x = lfilter([1 - r], [1, -2 * r * np.cos(th), r * r], x)
    return 0.3 * x / np.abs(x).max()


VOWELS = [
    ("a male", 750, 1200, 120),
    ("i male", 280, 2250, 120),
    ("u male", 310, 870, 120),
    ("e female", 500, 1900, 220),
    ("a female", 850, 1650, 220),
]


@pytest.mark.parametrize("sr", [8000, 16000, 22050, 48000])
@pytest.mark.parametrize(("name", "f1", "f2", "f0"), VOWELS)
def test_vowel_formants(sr: int, name: str, f1: float, f2: float, f0: float) -> None:
    windows = Framer(sr).push(vowel(f1, f2, f0, sr))[5:-5]
    feats = analyse(windows, sr, min(5000.0, sr / 2), 12 if sr > 8000 else 10)
    assert np.nanmedian(feats.f1) == pytest.approx(f1, rel=0.12), name
    assert np.nanmedian(feats.f2) == pytest.approx(f2, rel=0.08), name
    assert np.nanmedian(feats.f0) == pytest.approx(f0, rel=0.05), name


def test_noise_is_unvoiced() -> None:
    x = np.random.default_rng(0).normal(size=16000) * 0.1
    feats = analyse(Framer(16000).push(x), 16000, 5000.0, 12)
    assert np.isfinite(feats.f0).mean() < 0.1


def test_levinson_matches_solve() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(size=400)
    x = lfilter([1.0], [1.0, -0.5, 0.3], x)
    r = np.array([np.dot(x[: 400 - k], x[k:]) for k in range(5)])
    a = levinson(r[None, :], 4)[0]
    toeplitz = np.array([[r[abs(i - j)] for j in range(4)] for i in range(4)])
    expected = np.linalg.solve(toeplitz, -r[1:5])
    np.testing.assert_allclose(a[1:], expected, rtol=1e-6, atol=1e-9)


def test_silence_has_no_formants() -> None:
    feats = analyse(Framer(16000).push(np.zeros(8000)), 16000, 5000.0, 12)
    assert np.all(feats.power == 0)
    assert np.all(np.isnan(feats.f1))
