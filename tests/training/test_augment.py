"""Augmentation: every transform keeps the phones consistent with the audio; the effects are
what their names say (pitch, formants, delay-free codecs); chains are reproducible."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from lipstream.core.params import ALLOWED_RATES
from training import augment, corpus, speech


@pytest.fixture(scope="module")
def utt(tmp_path_factory: pytest.TempPathFactory) -> corpus.Utterance:
    (voice,) = [v for v in speech.VOICES if v.name == "kal16"]
    root = tmp_path_factory.mktemp("aug")
    text = "Bob made a map, and mum baked a pie."
    (u,) = speech.synthesise_voice(voice, [text], root)
    return u


CASES: list[tuple[str, dict[str, Any]]] = [
    ("vtl_warp", {"factor": 0.85}),
    ("vtl_warp", {"factor": 1.2}),
    ("pitch", {"semitones": 4.0}),
    ("pitch", {"semitones": -3.0}),
    ("tempo", {"factor": 1.2}),
    ("tempo", {"factor": 0.85}),
    ("speed", {"factor": 1.1}),
    ("reverb", {"rt60": 0.6, "drr_db": 0.0, "seed": 1}),
    ("noise", {"snr_db": 10.0, "beta": 1.0, "seed": 2}),
    ("lowpass", {"cutoff": 4000.0}),
    ("telephone", {}),
    ("codec", {"kind": "opus", "kbps": 16}),
    ("codec", {"kind": "mp3", "kbps": 32}),
    ("level", {"peak_dbfs": -20.0}),
]


def test_every_transform_is_covered() -> None:
    assert {name for name, _ in CASES} | {"babble"} == set(augment.TRANSFORMS)


@pytest.mark.parametrize(("name", "params"), CASES, ids=[f"{n}-{p}" for n, p in CASES])
def test_phones_stay_consistent_with_the_audio(
    utt: corpus.Utterance, name: str, params: dict[str, Any]
) -> None:
    x, sr = utt.read()
    y, sr2, ph = augment.TRANSFORMS[name](x, sr, utt.phones, **params)
    assert y.dtype == np.float64 and y.ndim == 1 and np.all(np.isfinite(y))
    assert len(ph) == len(utt.phones)
    assert [p.label for p in ph] == [p.label for p in utt.phones]
    assert abs(ph[-1].end - len(y) / sr2) <= 1.5 / sr2  # still covers the whole signal
    ratio = len(y) / len(x) if name in ("tempo", "speed") else 1.0  # duration changes only
    for p, q in zip(utt.phones, ph, strict=True):
        assert q.start == pytest.approx(p.start * ratio, abs=1e-9)
    if name in ("tempo", "speed"):
        assert ratio == pytest.approx(1.0 / params["factor"], rel=0.01)
    else:
        assert len(y) / sr2 == pytest.approx(len(x) / sr, abs=1.0 / sr2)
    # the lead pause stays quiet: nothing was shifted into it (codec delay, filter delay)
    lead = int(0.8 * utt.phones[0].end * sr2)
    speech = np.sqrt(np.mean(y[lead:] ** 2))
    if name != "noise":
        assert np.sqrt(np.mean(y[: int(0.8 * lead)] ** 2)) < 0.05 * speech


def _f0(y: np.ndarray, sr: int, phones: tuple[corpus.Phone, ...]) -> float:
    est = []
    for p in phones:
        if p.cls.is_vowel and p.end - p.start > 0.06:
            s = y[int(p.start * sr) : int(p.end * sr)]
            s = s - s.mean()
            ac = np.correlate(s, s, "full")[len(s) - 1 :]
            lo, hi = int(sr / 400), int(sr / 60)
            est.append(sr / (lo + int(np.argmax(ac[lo:hi]))))
    return float(np.median(est))


def _envelope_peak(y: np.ndarray, sr: int, phones: tuple[corpus.Phone, ...]) -> float:
    """Mean frequency of the long-term spectrum of the vowels below 4 kHz, smoothed (Hz)."""
    spec = np.zeros(513)
    for p in phones:
        if p.cls.is_vowel:
            s = y[int(p.start * sr) : int(p.end * sr)]
            for i in range(0, len(s) - 1024, 256):
                spec += np.abs(np.fft.rfft(s[i : i + 1024] * np.hanning(1024))) ** 2
    f = np.fft.rfftfreq(1024, 1 / sr)
    m = (f > 300) & (f < 4000)
    return float(np.sum(spec[m] * f[m]) / np.sum(spec[m]))


def test_pitch_moves_f0_not_formants(utt: corpus.Utterance) -> None:
    x, sr = utt.read()
    y, _, _ = augment.pitch(x, sr, utt.phones, 4.0)
    assert _f0(y, sr, utt.phones) / _f0(x, sr, utt.phones) == pytest.approx(2 ** (4 / 12), rel=0.06)
    assert _envelope_peak(y, sr, utt.phones) == pytest.approx(
        _envelope_peak(x, sr, utt.phones), rel=0.08
    )


def test_vtl_warp_moves_formants_not_f0(utt: corpus.Utterance) -> None:
    x, sr = utt.read()
    up, _, _ = augment.vtl_warp(x, sr, utt.phones, 1.2)
    down, _, _ = augment.vtl_warp(x, sr, utt.phones, 0.85)
    f0 = _f0(x, sr, utt.phones)
    assert _f0(up, sr, utt.phones) == pytest.approx(f0, rel=0.04)
    assert _f0(down, sr, utt.phones) == pytest.approx(f0, rel=0.04)
    e = _envelope_peak(x, sr, utt.phones)
    assert _envelope_peak(up, sr, utt.phones) > 1.05 * e
    assert _envelope_peak(down, sr, utt.phones) < 0.95 * e


@pytest.mark.parametrize(("kind", "kbps"), [("opus", 12), ("mp3", 32)])
def test_codec_delay_is_removed(utt: corpus.Utterance, kind: str, kbps: int) -> None:
    x, sr = utt.read()
    y, _, _ = augment.codec(x, sr, utt.phones, kind, kbps)
    assert augment.align_lag(x, y, sr // 10) == 0
    assert np.corrcoef(x, y)[0, 1] > 0.8


def test_align_lag_finds_a_known_delay() -> None:
    rng = np.random.default_rng(0)
    x = rng.standard_normal(8000)
    assert augment.align_lag(x, np.concatenate([np.zeros(37), x]), 100) == 37
    assert augment.align_lag(x, x[11:], 100) == -11


def test_babble_and_noise_reach_their_snr(utt: corpus.Utterance) -> None:
    x, sr = utt.read()
    others = [(np.sin(np.arange(20000) * 0.05), 16000), (np.cos(np.arange(9000) * 0.3), 8000)]
    for y, _, _ in (
        augment.babble(x, sr, utt.phones, 10.0, others, seed=3),
        augment.noise(x, sr, utt.phones, 10.0, 2.0, seed=3),
    ):
        n = y - x
        speech = np.concatenate(
            [x[int(p.start * sr) : int(p.end * sr)] for p in utt.phones if not p.cls.is_silence]
        )
        snr = 10 * np.log10(np.mean(speech**2) / np.mean(n**2))
        assert snr == pytest.approx(10.0, abs=0.5)


def test_chains_are_reproducible(utt: corpus.Utterance) -> None:
    x, sr = utt.read()
    chains = [augment.random_chain(np.random.default_rng(s)) for s in range(40)]
    assert chains[0] == augment.random_chain(np.random.default_rng(0))
    assert len({str(c) for c in chains}) == len(chains)
    used = {name for c in chains for name, _ in c}
    assert used == set(augment.TRANSFORMS) - {"speed"}  # 40 draws reach every kind
    others = [(x[::-1].copy(), sr)]
    for chain in chains[:3]:
        a = augment.apply_chain(x, sr, utt.phones, chain, others)
        b = augment.apply_chain(x, sr, utt.phones, chain, others)
        assert np.array_equal(a[0], b[0]) and a[1:] == b[1:]
        assert np.max(np.abs(a[0])) < 1.0


def test_bad_parameters_are_named(utt: corpus.Utterance) -> None:
    x, sr = utt.read()
    with pytest.raises(ValueError, match=r"factor=3\.0"):
        augment.vtl_warp(x, sr, utt.phones, 3.0)
    with pytest.raises(ValueError, match="kind='flac'"):
        augment.codec(x, sr, utt.phones, "flac", 32)
    with pytest.raises(ValueError, match="cutoff=-1"):
        augment.lowpass(x, sr, utt.phones, -1.0)
    same, _, _ = augment.lowpass(x[::2].copy(), 8000, utt.phones, 6000.0)  # above Nyquist
    assert np.array_equal(same, x[::2])
    with pytest.raises(ValueError, match="transform='echo'"):
        augment.apply_chain(x, sr, utt.phones, [("echo", {})])


@pytest.mark.parametrize("rate", [8000, 22050, 32000, 44100])
def test_random_chains_run_at_every_engine_rate(utt: corpus.Utterance, rate: int) -> None:
    """The engines' rates (flite kal 8 kHz ... festival czech_ph 44.1 kHz): every drawn chain
    runs and keeps the phones on the audio."""
    x, sr = utt.read()
    y = augment._resample(x, sr, rate)
    ph = utt.phones
    for s in range(8):
        chain = augment.random_chain(np.random.default_rng(1000 + s))
        z, sr2, ph2 = augment.apply_chain(y, rate, ph, chain, [(y[::-1].copy(), rate)])
        assert abs(ph2[-1].end - len(z) / sr2) <= 1.5 / sr2 + abs(ph[-1].end - len(y) / rate)
        assert np.all(np.isfinite(z)) and np.max(np.abs(z)) < 1.0, chain
        assert sr2 in ALLOWED_RATES
