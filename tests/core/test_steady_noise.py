"""Stream starts and steady noise never open the mouth (D2).

Every combination of a steady noise (white, pink, brown, 50 and 60 Hz mains hum with
harmonics, a fan: band noise with a blade-rate tone), a level (−70, −60, −50, −40 dBFS
RMS, full scale = RMS 1.0, so a full-scale sine is −3 dBFS) and a start (1 s of exact
digital silence first, or none): 2 s of the noise alone keep key 0 and ``lip_height`` 0
on every frame, and natural speech that follows (the noise going on under it, the speech
at −23 dBFS RMS) opens the mouth within 2 frames of its first vowel.  The noises are
generated from fixed seeds; the speech is ``tests/data/mfa_michael.wav``, whose first
vowel starts at 0.11 s (its Montreal Forced Aligner alignment,
``training/data/natural/mfa_tests/mfa_michael.TextGrid``: [m] 0–0.11 s, then [ɑ]).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest

from lipstream.core.analyze import analyze_samples

FloatArray = npt.NDArray[np.float64]

KINDS = ("white", "pink", "brown", "hum50", "hum60", "fan")
LEVELS_DBFS = (-70.0, -60.0, -50.0, -40.0)
NOISE_S = 2.0
SILENCE_S = 1.0
SPEECH_DBFS = -23.0
FIRST_VOWEL_S = 0.11  # mfa_michael.TextGrid: [ɑ] from 0.11 s
OPEN_WITHIN = 2  # output frames
FPS = 24


def _shaped(n: int, sr: int, gain: FloatArray, rng: np.random.Generator) -> FloatArray:
    """Gaussian noise whose amplitude spectrum is ``gain`` (per rfft bin)."""
    spec = np.fft.rfft(rng.normal(size=n)) * gain
    spec[0] = 0.0
    out: FloatArray = np.fft.irfft(spec, n)
    return out


def steady_noise(kind: str, n: int, sr: int, dbfs: float, seed: int = 0) -> FloatArray:
    """``n`` samples of noise ``kind`` at ``dbfs`` RMS (floats, full scale 1.0)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / sr
    f = np.maximum(np.fft.rfftfreq(n, 1.0 / sr), 20.0)
    if kind == "white":
        x = rng.normal(size=n)
    elif kind == "pink":  # power 1/f
        x = _shaped(n, sr, f**-0.5, rng)
    elif kind == "brown":  # power 1/f²
        x = _shaped(n, sr, 1.0 / f, rng)
    elif kind in ("hum50", "hum60"):  # mains: the fundamental and 9 harmonics, 1/k
        f0 = 50.0 if kind == "hum50" else 60.0
        x = sum(
            np.sin(2 * np.pi * k * f0 * t + rng.uniform(0, 2 * np.pi)) / k for k in range(1, 11)
        )
    elif kind == "fan":  # a band around 600 Hz (one octave) and a 120 Hz blade rate
        band = _shaped(n, sr, np.exp(-0.5 * (np.log(f / 600.0) / 0.5) ** 2), rng)
        band /= np.sqrt(np.mean(band**2))
        x = band + 0.5 * sum(
            a * np.sin(2 * np.pi * k * 120.0 * t + rng.uniform(0, 2 * np.pi))
            for k, a in ((1, 1.0), (2, 0.5), (3, 0.25))
        )
    else:
        raise ValueError(kind)
    x = np.asarray(x, dtype=np.float64)
    return x / math.sqrt(float(np.mean(x**2))) * 10 ** (dbfs / 20)


@pytest.fixture(scope="module")
def speech_at_level(natural_speech: tuple[np.ndarray, int]) -> tuple[FloatArray, int]:
    x, sr = natural_speech
    x = np.asarray(x, dtype=np.float64)
    return x / math.sqrt(float(np.mean(x**2))) * 10 ** (SPEECH_DBFS / 20), sr


def test_the_noises_are_what_they_say(speech_at_level: tuple[FloatArray, int]) -> None:
    _, sr = speech_at_level
    n = 2 * sr
    spectra = {}
    for kind in KINDS:
        x = steady_noise(kind, n, sr, -40.0)
        assert math.isclose(20 * math.log10(math.sqrt(np.mean(x**2))), -40.0, abs_tol=1e-9)
        assert np.array_equal(x, steady_noise(kind, n, sr, -40.0))  # deterministic
        spectra[kind] = np.abs(np.fft.rfft(x)) ** 2
    freqs = np.fft.rfftfreq(n, 1.0 / sr)

    def band(kind: str, lo: float, hi: float) -> float:
        sel = (freqs >= lo) & (freqs < hi)
        return float(np.mean(spectra[kind][sel]))

    # power per Hz falls 0, 10 and 20 dB per decade from 100 Hz to 1 kHz
    for kind, slope in (("white", 0.0), ("pink", -10.0), ("brown", -20.0)):
        got = 10 * math.log10(band(kind, 900, 1100) / band(kind, 90, 110))
        assert abs(got - slope) < 1.5, (kind, got)
    for kind, f0 in (("hum50", 50.0), ("hum60", 60.0), ("fan", 120.0)):
        peak = freqs[np.argmax(spectra[kind][freqs < 200])]
        assert abs(peak - f0) < 1.0, kind


@pytest.mark.timeout(120)
@pytest.mark.parametrize("silence", [True, False], ids=["after-silence", "no-silence"])
@pytest.mark.parametrize("dbfs", LEVELS_DBFS, ids=lambda d: f"{d:g}dBFS")
@pytest.mark.parametrize("kind", KINDS)
def test_steady_noise_keeps_the_mouth_closed_and_speech_opens_it(
    kind: str, dbfs: float, silence: bool, speech_at_level: tuple[FloatArray, int]
) -> None:
    x, sr = speech_at_level
    zeros = np.zeros(int(SILENCE_S * sr) if silence else 0)
    noise = steady_noise(kind, int(NOISE_S * sr), sr, dbfs)
    under = steady_noise(kind, x.size, sr, dbfs, seed=1)  # the noise goes on under the voice
    sig = np.concatenate([zeros, noise, x + under])
    frames = analyze_samples(sig, sr, fps=FPS, outputs=frozenset()).frames
    start = zeros.size + noise.size  # the first sample of speech
    during = [f for f in frames if zeros.size <= f.sample < start]
    assert len(during) >= NOISE_S * FPS - 1
    opened = [(f.index, f.key, round(f.lip_height, 3)) for f in during if f.key or f.lip_height]
    assert not opened, f"the noise opened the mouth: (frame, key, lip) {opened[:8]}"
    vowel = start + round(FIRST_VOWEL_S * sr)
    first = next(f.index for f in frames if f.sample >= vowel)
    opens = [f.index for f in frames if f.sample >= start and f.key > 0 and f.lip_height > 0]
    assert opens and opens[0] <= first + OPEN_WITHIN, (first, opens[:3])


@pytest.mark.timeout(120)
@pytest.mark.parametrize("dbfs", (-60.0, -40.0), ids=lambda d: f"{d:g}dBFS")
@pytest.mark.parametrize("kind", KINDS)
def test_a_short_noise_after_silence_and_the_noise_after_the_speech_stay_closed(
    kind: str, dbfs: float, speech_at_level: tuple[FloatArray, int]
) -> None:
    """The issue's own case: 1 s of zeros, 0.5 s of noise, speech (the zeros still
    inside the floor's 2 s window when it starts), then 1 s more of the noise."""
    x, sr = speech_at_level
    zeros = np.zeros(sr)
    noise = steady_noise(kind, sr // 2, sr, dbfs)
    under = steady_noise(kind, x.size, sr, dbfs, seed=1)
    tail = steady_noise(kind, sr, sr, dbfs, seed=2)
    sig = np.concatenate([zeros, noise, x + under, tail])
    frames = analyze_samples(sig, sr, fps=FPS, outputs=frozenset()).frames
    start, end = zeros.size + noise.size, zeros.size + noise.size + x.size
    quiet = [f for f in frames if zeros.size <= f.sample < start or f.sample >= end + sr // 10]
    opened = [(f.index, f.key, round(f.lip_height, 3)) for f in quiet if f.key or f.lip_height]
    assert not opened, f"the noise opened the mouth: (frame, key, lip) {opened[:8]}"
    assert any(f.key == 2 for f in frames if start <= f.sample < end)
