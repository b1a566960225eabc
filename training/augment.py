"""Augmentation that imitates real speakers, rooms and channels, seeded and reproducible.

Every transform is a small function `(samples, sr, phones, ...) -> (samples, sr, phones)` on
float64 mono samples in [-1, 1), the sample rate in Hz and the utterance's phones
(training.corpus.Phone, seconds). A transform that changes the duration scales every phone time
by the exact length ratio, so phones that covered the input cover the output.

Speaker:  `vtl_warp` (formants ×factor, pitch and timing kept: the LPC envelope of each
          STFT frame is warped, the harmonic fine structure kept), `pitch` (sox WSOLA pitch
          shift with the formants put back by `vtl_warp`), `tempo` (sox WSOLA), `speed`
          (resampling: pitch, formants and tempo together, Kaldi's speed perturbation).
Room:     `reverb` (a synthetic impulse response: direct path, sparse early reflections and
          an exponentially decaying noise tail with a given RT60).
Noise:    `noise` (1/f^beta coloured noise at an SNR over the speech phones), `babble` (a
          sum of other utterances at an SNR).
Channel:  `telephone` (300-3400 Hz band, 8 kHz), `lowpass`, `codec` (Opus through
          opus-tools, MP3 through lame; the decoded signal is realigned to the input by
          cross-correlation, so the codec's delay never shifts the phones), `level`.

`random_chain(rng)` draws one chain of named transforms with parameters; `apply_chain` runs
it. Same seed, same chain, same samples (the noise generators are seeded from the chain).
"""

from __future__ import annotations

import os
import signal
import subprocess
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import replace
from math import gcd
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import signal as sps
from scipy.io import wavfile

from training.corpus import Phone

FloatArray = npt.NDArray[np.float64]
Phones = tuple[Phone, ...]
Result = tuple[FloatArray, int, Phones]
TOOL_TIMEOUT_S = 60.0
CODECS = ("opus", "mp3")
MAX_CODEC_LAG_S = 0.1  # search range of the realignment after a codec


class AugmentError(RuntimeError):
    pass


def scale_phones(phones: Phones, factor: float) -> Phones:
    """Every phone time multiplied by `factor`."""
    return tuple(replace(p, start=p.start * factor, end=p.end * factor) for p in phones)


def _fit(y: FloatArray, n: int) -> FloatArray:
    """`y` cut or zero-padded to n samples."""
    return y[:n] if len(y) >= n else np.concatenate([y, np.zeros(n - len(y))])


def _run(cmd: Sequence[str], what: str) -> None:
    proc = subprocess.Popen(
        list(cmd), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
    )
    try:
        _, err = proc.communicate(timeout=TOOL_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise AugmentError(f"{what}: {cmd[0]} timed out") from None
    if proc.returncode != 0:
        raise AugmentError(f"{what}: {cmd[0]} exited {proc.returncode}: {err.decode()[-300:]}")


def _through(
    x: FloatArray,
    sr: int,
    make_cmd: Callable[[Path, Path], list[str]],
    what: str,
    out_name: str = "out.wav",
    int16: bool = False,
) -> tuple[FloatArray, int]:
    """Write x to a temp WAV, run a tool on it, read its WAV output back (float64)."""
    with tempfile.TemporaryDirectory(prefix="lipstream-augment-") as tmp:
        src, dst = Path(tmp) / "in.wav", Path(tmp) / out_name
        clipped = np.clip(x, -1.0, 1.0 - 1.0 / 32768)
        if int16:
            wavfile.write(src, sr, np.round(clipped * 32767).astype(np.int16))
        else:
            wavfile.write(src, sr, clipped.astype(np.float32))
        for cmd in _commands(make_cmd(src, dst)):
            _run(cmd, what)
        rate, data = wavfile.read(dst.with_suffix(".wav"))
    arr = np.asarray(data)
    if arr.ndim == 2:
        arr = arr.mean(axis=1)
    if arr.dtype == np.int16:
        return arr.astype(np.float64) / 32768.0, int(rate)
    return arr.astype(np.float64), int(rate)


def _commands(cmd: list[str]) -> list[list[str]]:
    """A command list split on '&&' into successive commands (no shell)."""
    out: list[list[str]] = [[]]
    for part in cmd:
        if part == "&&":
            out.append([])
        else:
            out[-1].append(part)
    return out


# ------------------------------------------------------------------------------ speaker


def _stft_params(sr: int) -> tuple[int, int]:
    n_fft = 1 << int(np.ceil(np.log2(0.032 * sr)))  # ~32 ms frames
    return n_fft, n_fft // 4


def _lpc_log_envelopes(power: FloatArray, order: int) -> FloatArray:
    """Log LPC envelopes (bins, frames) from STFT power spectra (bins, frames): the
    autocorrelation is the inverse FFT of the power; Levinson-Durbin for all frames at once."""
    n_fft = 2 * (power.shape[0] - 1)
    r = np.fft.irfft(power, n=n_fft, axis=0)[: order + 1].T.copy()  # (frames, order+1)
    r[:, 0] = r[:, 0] * (1.0 + 1e-6) + 1e-12  # a white-noise floor keeps every frame stable
    a = np.zeros((r.shape[0], order + 1))
    a[:, 0] = 1.0
    err = r[:, 0].copy()
    for i in range(1, order + 1):
        k = -np.einsum("fj,fj->f", a[:, :i], r[:, i:0:-1]) / err
        a[:, 1 : i + 1] = a[:, 1 : i + 1] + k[:, None] * a[:, i - 1 :: -1][:, :i]
        err = err * (1.0 - k * k)
    spec = np.fft.rfft(a, n=n_fft, axis=1).T  # (bins, frames)
    return np.asarray(-np.log(np.abs(spec) + 1e-9), dtype=np.float64)


def vtl_warp(samples: FloatArray, sr: int, phones: Phones, factor: float) -> Result:
    """Scale the formants by `factor` (>1: shorter vocal tract, a child or a smaller adult;
    <1: longer), keeping pitch and timing. Per STFT frame (~32 ms) the spectrum is divided
    into an LPC envelope (order 2 + sr/1000) and the residual fine structure; the envelope is
    resampled on the frequency axis (f -> f*factor), the fine structure and phases kept."""
    if not 0.5 <= factor <= 2.0:
        raise ValueError(f"factor={factor!r} outside [0.5, 2]")
    n = len(samples)
    n_fft, hop = _stft_params(sr)
    _, _, z = sps.stft(samples, sr, nperseg=n_fft, noverlap=n_fft - hop, boundary="even")
    env = _lpc_log_envelopes(np.abs(z) ** 2, 2 + sr // 1000)
    n_bins = env.shape[0]
    src = np.arange(n_bins, dtype=np.float64) / factor
    pos = np.minimum(src, n_bins - 1.0)
    i0 = np.minimum(pos.astype(np.int64), n_bins - 2)
    w = (pos - i0)[:, None]
    warped = env[i0] * (1.0 - w) + env[i0 + 1] * w
    # beyond the source's Nyquist (factor > 1) the envelope decays instead of holding
    warped[src > n_bins - 1] -= 6.0
    z2 = np.exp(warped - env) * z
    _, y = sps.istft(z2, sr, nperseg=n_fft, noverlap=n_fft - hop, boundary=True)
    return _fit(np.asarray(y, dtype=np.float64), n), sr, phones


def _sox(samples: FloatArray, sr: int, effect: list[str], what: str) -> FloatArray:
    y, rate = _through(
        samples,
        sr,
        lambda a, b: ["sox", "-q", str(a), "-e", "floating-point", "-b", "32", str(b), *effect],
        what,
    )
    if rate != sr:
        raise AugmentError(f"{what}: sox changed the rate {sr} -> {rate}")
    return y


def tempo(samples: FloatArray, sr: int, phones: Phones, factor: float) -> Result:
    """Speak `factor` times faster (pitch and formants kept; sox `tempo -s`, WSOLA)."""
    if not 0.5 <= factor <= 2.0:
        raise ValueError(f"factor={factor!r} outside [0.5, 2]")
    y = _sox(samples, sr, ["tempo", "-s", f"{factor:.6f}"], f"tempo {factor}")
    return y, sr, scale_phones(phones, len(y) / len(samples))


def pitch(samples: FloatArray, sr: int, phones: Phones, semitones: float) -> Result:
    """Shift F0 by `semitones`, duration and formants kept (sox `pitch` shifts the whole
    spectrum; `vtl_warp` by the inverse ratio puts the envelope back)."""
    if not -12.0 <= semitones <= 12.0:
        raise ValueError(f"semitones={semitones!r} outside [-12, 12]")
    y = _fit(_sox(samples, sr, ["pitch", f"{100 * semitones:.1f}"], "pitch"), len(samples))
    return vtl_warp(y, sr, phones, 2.0 ** (-semitones / 12.0))


def _resample(x: FloatArray, sr: int, new_sr: int) -> FloatArray:
    g = gcd(sr, new_sr)
    return np.asarray(sps.resample_poly(x, new_sr // g, sr // g), dtype=np.float64)


def speed(samples: FloatArray, sr: int, phones: Phones, factor: float) -> Result:
    """Play `factor` times faster: pitch, formants and tempo all scaled (resampling)."""
    if not 0.5 <= factor <= 2.0:
        raise ValueError(f"factor={factor!r} outside [0.5, 2]")
    target = round(sr / factor)
    y = _resample(samples, sr, target)  # the same sound in fewer samples, played at sr
    return y, sr, scale_phones(phones, len(y) / len(samples))


# --------------------------------------------------------------------------------- room


def room_impulse(sr: int, rt60: float, drr_db: float, rng: np.random.Generator) -> FloatArray:
    """A synthetic room impulse response: unit direct path at t=0, 6 early reflections in
    the first 3-25 ms, then Gaussian noise decaying 60 dB in `rt60` seconds from 5 ms; the
    reflections and tail together carry 10^(-drr_db/10) of the direct path's energy."""
    if not 0.05 <= rt60 <= 3.0:
        raise ValueError(f"rt60={rt60!r} outside [0.05, 3] s")
    if not -10.0 <= drr_db <= 30.0:
        raise ValueError(f"drr_db={drr_db!r} outside [-10, 30] dB")
    n = int(rt60 * sr)
    t = np.arange(n) / sr
    h = rng.standard_normal(n) * 10.0 ** (-3.0 * t / rt60)
    h[: int(0.005 * sr)] = 0.0
    for _ in range(6):
        h[int(rng.uniform(0.003, 0.025) * sr)] += rng.uniform(-3.0, 3.0)
    h[0] = 0.0
    h *= np.sqrt(10.0 ** (-drr_db / 10.0) / max(float(np.sum(h**2)), 1e-12))
    h[0] = 1.0
    return h


def reverb(
    samples: FloatArray, sr: int, phones: Phones, rt60: float, drr_db: float, seed: int
) -> Result:
    """Convolve with `room_impulse` (direct path first: no delay); length kept, peak kept."""
    h = room_impulse(sr, rt60, drr_db, np.random.default_rng(seed))
    y = sps.fftconvolve(samples, h)[: len(samples)]
    peak_in, peak_out = np.max(np.abs(samples)), np.max(np.abs(y))
    if peak_out > 0:
        y = y * (peak_in / peak_out)
    return np.asarray(y, dtype=np.float64), sr, phones


# -------------------------------------------------------------------------------- noise


def _speech_power(samples: FloatArray, sr: int, phones: Phones) -> float:
    mask = np.zeros(len(samples), dtype=bool)
    for p in phones:
        if not p.cls.is_silence:
            mask[int(p.start * sr) : int(np.ceil(p.end * sr))] = True
    seg = samples[mask] if mask.any() else samples
    return float(np.mean(seg**2)) if len(seg) else 0.0


def _add_at_snr(
    samples: FloatArray, sr: int, phones: Phones, n: FloatArray, snr_db: float
) -> FloatArray:
    p_s = _speech_power(samples, sr, phones)
    p_n = float(np.mean(n**2))
    if p_s <= 0 or p_n <= 0:
        return samples
    return np.asarray(samples + n * np.sqrt(p_s / p_n * 10.0 ** (-snr_db / 10.0)))


def coloured_noise(n: int, beta: float, rng: np.random.Generator) -> FloatArray:
    """n samples of noise with power spectrum ∝ 1/f^beta (0 white, 1 pink, 2 brown)."""
    spec = rng.standard_normal(n // 2 + 1) + 1j * rng.standard_normal(n // 2 + 1)
    f = np.arange(n // 2 + 1, dtype=np.float64)
    f[0] = 1.0
    y = np.fft.irfft(spec / f ** (beta / 2.0), n=n)
    return np.asarray(y / (np.std(y) + 1e-12), dtype=np.float64)


def noise(
    samples: FloatArray, sr: int, phones: Phones, snr_db: float, beta: float, seed: int
) -> Result:
    """Add 1/f^beta noise at `snr_db` over the speech (non-silence) phones."""
    n = coloured_noise(len(samples), beta, np.random.default_rng(seed))
    return _add_at_snr(samples, sr, phones, n, snr_db), sr, phones


def babble(
    samples: FloatArray,
    sr: int,
    phones: Phones,
    snr_db: float,
    others: Sequence[tuple[FloatArray, int]],
    seed: int,
) -> Result:
    """Add the sum of `others` (other utterances, any rate; each looped from a random offset
    and normalised) at `snr_db` over the speech phones: a room of other talkers."""
    if not others:
        raise ValueError("babble needs at least one other utterance")
    rng = np.random.default_rng(seed)
    mix = np.zeros(len(samples))
    for x, rate in others:
        y = _resample(x, rate, sr) if rate != sr else x
        y = y / (np.std(y) + 1e-12)
        y = np.roll(np.resize(y, len(samples)), int(rng.integers(0, max(1, len(y)))))
        mix += y
    return _add_at_snr(samples, sr, phones, mix, snr_db), sr, phones


# ------------------------------------------------------------------------------ channel


def lowpass(samples: FloatArray, sr: int, phones: Phones, cutoff: float) -> Result:
    """Zero-phase 8th-order Butterworth low-pass at `cutoff` Hz (no delay); a cutoff at or
    above 0.95 of the Nyquist frequency leaves the (already narrower) signal as it is."""
    if cutoff <= 0:
        raise ValueError(f"cutoff={cutoff!r} <= 0")
    if cutoff >= 0.95 * sr / 2:
        return samples, sr, phones
    sos = sps.butter(8, cutoff, btype="lowpass", fs=sr, output="sos")
    return np.asarray(sps.sosfiltfilt(sos, samples), dtype=np.float64), sr, phones


def telephone(samples: FloatArray, sr: int, phones: Phones) -> Result:
    """Narrow-band telephone: zero-phase 300-3400 Hz band-pass, resampled to 8 kHz."""
    sos = sps.butter(6, (300.0, 3400.0), btype="bandpass", fs=sr, output="sos")
    y = np.asarray(sps.sosfiltfilt(sos, samples), dtype=np.float64)
    return (_resample(y, sr, 8000) if sr != 8000 else y), 8000, phones


def align_lag(reference: FloatArray, y: FloatArray, max_lag: int) -> int:
    """The lag d (|d| <= max_lag) maximising the cross-correlation: y[t + d] ≈ reference[t]."""
    n = min(len(reference), len(y))
    c = sps.correlate(y[:n], reference[:n], mode="full", method="fft")
    mid = n - 1
    lo, hi = max(0, mid - max_lag), min(len(c), mid + max_lag + 1)
    return int(np.argmax(c[lo:hi])) + lo - mid


def codec(samples: FloatArray, sr: int, phones: Phones, kind: str, kbps: int) -> Result:
    """Encode and decode through a lossy codec: `opus` (opusenc/opusdec, 48 kHz inside,
    decoded back at `sr`) or `mp3` (lame). The codec delay is measured on the signal by
    cross-correlation and removed, so samples stay aligned with `phones`."""
    if kind not in CODECS:
        raise ValueError(f"kind={kind!r} not in {CODECS}")
    if not 6 <= kbps <= 320:
        raise ValueError(f"kbps={kbps!r} outside [6, 320]")

    def cmd(a: Path, b: Path) -> list[str]:
        enc = b.with_suffix("." + kind)
        if kind == "opus":
            return [
                "opusenc",
                "--quiet",
                "--bitrate",
                str(kbps),
                str(a),
                str(enc),
                "&&",
                "opusdec",
                "--quiet",
                "--rate",
                str(sr),
                "--float",
                str(enc),
                str(b),
            ]
        return [
            "lame",
            "--quiet",
            "-b",
            str(kbps),
            str(a),
            str(enc),
            "&&",
            "lame",
            "--quiet",
            "--decode",
            str(enc),
            str(b),
        ]

    y, rate = _through(samples, sr, cmd, f"codec {kind}", int16=kind == "mp3")
    if rate != sr:
        y = _resample(y, rate, sr)
    lag = align_lag(samples, y, int(MAX_CODEC_LAG_S * sr))
    y = y[lag:] if lag >= 0 else np.concatenate([np.zeros(-lag), y])
    return _fit(y, len(samples)), sr, phones


def level(samples: FloatArray, sr: int, phones: Phones, peak_dbfs: float) -> Result:
    """Scale so that the peak is at `peak_dbfs` (<= 0)."""
    if peak_dbfs > 0:
        raise ValueError(f"peak_dbfs={peak_dbfs!r} > 0")
    peak = float(np.max(np.abs(samples))) if len(samples) else 0.0
    if peak == 0:
        return samples, sr, phones
    return samples * (10.0 ** (peak_dbfs / 20.0) / peak), sr, phones


# -------------------------------------------------------------------------------- chains

Step = tuple[str, dict[str, Any]]
TRANSFORMS: dict[str, Callable[..., Result]] = {
    "vtl_warp": vtl_warp,
    "pitch": pitch,
    "tempo": tempo,
    "speed": speed,
    "reverb": reverb,
    "noise": noise,
    "babble": babble,
    "lowpass": lowpass,
    "telephone": telephone,
    "codec": codec,
    "level": level,
}


def random_chain(rng: np.random.Generator, babble_available: bool = True) -> list[Step]:
    """One random chain: speaker (formants, pitch, tempo), room, noise, channel, level.
    Parameters are plain numbers (the chain is JSON and keys the augmentation cache)."""
    chain: list[Step] = []
    u = rng.uniform
    if u() < 0.7:
        chain.append(("vtl_warp", {"factor": round(float(u(0.85, 1.2)), 3)}))
    if u() < 0.5:
        chain.append(("pitch", {"semitones": round(float(u(-4.0, 4.0)), 2)}))
    if u() < 0.5:
        chain.append(("tempo", {"factor": round(float(u(0.85, 1.2)), 3)}))
    if u() < 0.4:
        seed = int(rng.integers(2**31))
        rt60, drr = round(float(u(0.15, 0.8)), 3), round(float(u(-2.0, 12.0)), 1)
        chain.append(("reverb", {"rt60": rt60, "drr_db": drr, "seed": seed}))
    r = u()
    if r < 0.35:
        beta = float(rng.choice([0.0, 1.0, 2.0]))
        seed = int(rng.integers(2**31))
        chain.append(("noise", {"snr_db": round(float(u(5, 30)), 1), "beta": beta, "seed": seed}))
    elif r < 0.55 and babble_available:
        seed = int(rng.integers(2**31))
        chain.append(("babble", {"snr_db": round(float(u(5, 20)), 1), "seed": seed}))
    r = u()
    if r < 0.25:
        chain.append(("telephone", {}))
    elif r < 0.35:
        chain.append(("lowpass", {"cutoff": round(float(u(3500, 7000)))}))
    if u() < 0.3:
        kind = str(rng.choice(CODECS))
        kbps = int(rng.choice([12, 16, 24, 32] if kind == "opus" else [32, 48, 64]))
        chain.append(("codec", {"kind": kind, "kbps": kbps}))
    chain.append(("level", {"peak_dbfs": round(float(u(-30.0, -1.0)), 1)}))
    return chain


def apply_chain(
    samples: FloatArray,
    sr: int,
    phones: Phones,
    chain: Sequence[Step],
    babble_sources: Sequence[tuple[FloatArray, int]] = (),
) -> Result:
    """Run the named transforms of `chain` in order; `babble` takes `babble_sources`."""
    for name, params in chain:
        if name not in TRANSFORMS:
            raise ValueError(f"transform={name!r} not in {sorted(TRANSFORMS)}")
        extra: dict[str, Any] = {"others": babble_sources} if name == "babble" else {}
        samples, sr, phones = TRANSFORMS[name](samples, sr, phones, **params, **extra)
    peak = float(np.max(np.abs(samples))) if len(samples) else 0.0
    if peak >= 1.0:  # never clip: a chain ending without `level` is scaled under full scale
        samples = samples * (0.99 / peak)
    return samples, sr, phones
