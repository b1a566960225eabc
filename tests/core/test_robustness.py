"""The same speech quieter or in noise gives nearly the same mouth (departure D2).

The adaptive power threshold follows the noise floor and the speech level, so
−20 dB of gain changes nothing and white noise at 20 dB SNR changes little; the
paper's fixed threshold (kept as ``power="fixed"``) does not survive either.
"""

from __future__ import annotations

import numpy as np
import pytest

from lipstream.core.analyze import analyze_samples


def padded(speech: tuple[np.ndarray, int]) -> tuple[np.ndarray, int]:
    x, sr = speech
    return np.concatenate([np.zeros(sr // 2), x, np.zeros(sr // 2)]), sr


def tracks(x: np.ndarray, sr: int, **kw: object) -> tuple[np.ndarray, np.ndarray]:
    frames = analyze_samples(x, sr, outputs=frozenset(), **kw).frames  # type: ignore[arg-type]
    return np.array([f.key for f in frames]), np.array([f.lip_height for f in frames])


def speech_rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x[np.abs(x) > 1e-4] ** 2)))


def test_minus_20_db_is_the_same(speech: tuple[np.ndarray, int]) -> None:
    x, sr = padded(speech)
    k0, l0 = tracks(x, sr)
    k1, l1 = tracks(x * 10 ** (-20 / 20), sr)
    assert np.mean(k0 == k1) >= 0.98
    assert np.mean(np.abs(l0 - l1)) < 0.02


def test_20_db_snr_noise_is_nearly_the_same(speech: tuple[np.ndarray, int]) -> None:
    x, sr = padded(speech)
    noise = np.random.default_rng(0).normal(size=x.size) * speech_rms(x) * 10 ** (-20 / 20)
    k0, l0 = tracks(x, sr)
    k1, l1 = tracks(x + noise, sr)
    assert np.mean(k0 == k1) >= 0.85
    assert np.corrcoef(l0, l1)[0, 1] >= 0.9
    # the pauses stay closed in the noise
    lead = sr // 2 * 24 // sr
    assert np.all(k1[2 : lead - 2] == 0)


@pytest.mark.parametrize("gain_db", [-20.0])
def test_fixed_threshold_is_not_robust(speech: tuple[np.ndarray, int], gain_db: float) -> None:
    """The paper's fixed 1e4 threshold is kept as an option, and shows why D2 exists.

    With the per-peak key images (``keys="peaks"``) the drawing follows the tracker's
    periods; the default ``levels`` keys also read the adaptive level and floor (D10),
    which hides the fixed threshold's fault from the key track.
    """
    x, sr = padded(speech)
    noise = np.random.default_rng(0).normal(size=x.size) * speech_rms(x) * 10 ** (-20 / 20)
    k0, _ = tracks(x, sr, power="fixed", keys="peaks")
    k1, _ = tracks(x + noise, sr, power="fixed", keys="peaks")
    k2, _ = tracks(x * 10 ** (gain_db / 20), sr, power="fixed", keys="peaks")
    assert np.mean(k0 == k1) < 0.8
    assert np.mean(k0 == k2) < 0.95
