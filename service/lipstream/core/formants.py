"""Per-frame acoustic analysis: pre-emphasis, Hamming window, LPC, F1/F2, power.

All functions take a batch of windows, shape ``(m, win + 1)`` (column 0 is the
sample before the window, for the pre-emphasis), and return arrays of length ``m``.
Each row is analysed on its own, so results do not depend on how frames are
batched (chunk invariance).

LPC at an internal rate (departure D1): rather than resample the signal, the
autocorrelation is taken from the power spectrum of the windowed frame truncated at
``cutoff`` (Makhoul's selective linear prediction).  That is the autocorrelation of
the frame band-limited to ``cutoff`` and sampled at ``2 · cutoff``, exact for any
input rate, and frame-local (no resampler state to carry between chunks).  The
order for 10 kHz is 12 (two poles per kHz plus two); bench/formants.py compares
orders and cut-offs against Praat.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import numpy.typing as npt

from lipstream.core import kernels
from lipstream.core.params import PRE_EMPHASIS

FloatArray = npt.NDArray[np.float64]

#: Formant candidates: poles with a frequency in this range and a bandwidth below
#: MAX_BANDWIDTH_HZ (wider poles shape the spectral tilt, not a resonance).
MIN_FORMANT_HZ = 150.0
MAX_BANDWIDTH_HZ = 600.0
#: Pitch search range for gender=auto and voicing (Hz).
F0_MIN, F0_MAX = 60.0, 400.0
VOICING_MIN = 0.3
#: Band edges (Hz) of the spectral cues used by the closure detector and visemes.
LOW_BAND_HZ = 400.0
HIGH_BAND_HZ = 3000.0
BAND_LO_HZ = 250.0
N_BANDS = 18
BANDS_HZ = (100.0, 7600.0)


@lru_cache(maxsize=32)
def _mel_matrix(nfft: int, sample_rate: int) -> FloatArray:
    """Triangular mel filters, shape ``(nfft // 2 + 1, N_BANDS)``."""

    def mel(f: FloatArray | float) -> FloatArray:
        return np.asarray(2595.0 * np.log10(1.0 + np.asarray(f) / 700.0))

    edges_mel = np.linspace(mel(BANDS_HZ[0]), mel(BANDS_HZ[1]), N_BANDS + 2)
    edges = 700.0 * (10 ** (edges_mel / 2595.0) - 1.0)
    freqs = np.arange(nfft // 2 + 1) * sample_rate / nfft
    m = np.zeros((freqs.size, N_BANDS))
    for b in range(N_BANDS):
        lo, c, hi = edges[b], edges[b + 1], edges[b + 2]
        up = (freqs - lo) / (c - lo)
        down = (hi - freqs) / (hi - c)
        m[:, b] = np.clip(np.minimum(up, down), 0.0, None)
    return m


@dataclass(frozen=True, slots=True)
class FrameFeatures:
    """Features of ``m`` analysis frames (100 Hz).  All arrays have shape ``(m,)``.

    f1, f2: first two formants in Hz (NaN where fewer than two resonances).
    power: mean square of the frame in int16 units (the paper's "power"), ≥ 0.
    band_power: the same, counting only 250 Hz .. the LPC cut-off (speech band), so
        rumble, hum and DC below 250 Hz do not pass for voice (D2).
    low_ratio: energy below 400 Hz / energy below the LPC cut-off (0..1).
    high_ratio: energy above 3 kHz / total energy up to Nyquist (0..1).
    f0: pitch in Hz (NaN where unvoiced); voicing: normalised autocorrelation peak.
    bands: ``(m, N_BANDS)`` log10 energies (int16² units, +1) of mel-spaced bands from
        100 Hz to 7.6 kHz (bands above the Nyquist frequency are 0): the spectral
        shape for consonant cues and visemes.
    """

    f1: FloatArray
    f2: FloatArray
    power: FloatArray
    band_power: FloatArray
    low_ratio: FloatArray
    high_ratio: FloatArray
    f0: FloatArray
    voicing: FloatArray
    bands: FloatArray

    @staticmethod
    def concat(parts: list[FrameFeatures]) -> FrameFeatures:
        names = FrameFeatures.__slots__
        return FrameFeatures(*(np.concatenate([getattr(p, n) for p in parts]) for n in names))

    def __len__(self) -> int:
        return int(self.f1.shape[0])

    def rows(self, start: int, stop: int) -> FrameFeatures:
        """Frames ``start:stop`` (views, no copy)."""
        return FrameFeatures(*(getattr(self, n)[start:stop] for n in FrameFeatures.__slots__))


@lru_cache(maxsize=32)
def _plan(
    win: int, sample_rate: int, cutoff: float, order: int
) -> tuple[FloatArray, int, int, FloatArray]:
    """Hamming window, FFT size, number of kept bins, and the LPC lag window."""
    window = np.hamming(win)
    nfft = 1 << int(np.ceil(np.log2(2 * win)))
    kept = int(np.floor(cutoff / sample_rate * nfft))
    internal_rate = 2.0 * kept * sample_rate / nfft
    # Gaussian lag window (60 Hz) against pitch-harmonic bias in high voices, and a
    # -40 dB white-noise floor (1 + 1e-4 on r[0]) so Levinson stays stable.
    lags = np.arange(order + 1)
    lagwin = np.exp(-0.5 * (2 * np.pi * 60.0 * lags / internal_rate) ** 2)
    lagwin[0] *= 1.0 + 1e-4
    return window, nfft, kept, lagwin


def internal_rate(sample_rate: int, win: int, cutoff: float, order: int) -> float:
    """The rate (Hz) at which LPC sees the band-limited frame."""
    _, nfft, kept, _ = _plan(win, sample_rate, cutoff, order)
    return 2.0 * kept * sample_rate / nfft


def levinson(r: FloatArray, order: int) -> FloatArray:
    """Levinson–Durbin on autocorrelations ``r`` ``(m, order+1)`` → ``a`` ``(m, order+1)``.

    ``a[:, 0] == 1``; the predictor is ``A(z) = sum a_k z^-k``.  Rows with r[0] == 0
    give ``a = [1, 0, ...]``.
    """
    m = r.shape[0]
    a = np.zeros((m, order + 1))
    a[:, 0] = 1.0
    err = r[:, 0].copy()
    ok = err > 0
    err[~ok] = 1.0
    for i in range(1, order + 1):
        acc = (
            r[:, i] + np.einsum("mk,mk->m", a[:, 1:i], r[:, i - 1 : 0 : -1])
            if i > 1
            else r[:, 1].copy()
        )
        k = -acc / err
        k[~ok] = 0.0
        k = np.clip(k, -0.9999, 0.9999)
        prev = a[:, 1:i].copy()
        a[:, 1:i] = prev + k[:, None] * prev[:, ::-1]
        a[:, i] = k
        err = err * (1.0 - k * k)
    return a


def formants_from_lpc(a: FloatArray, rate: float) -> tuple[FloatArray, FloatArray]:
    """F1, F2 (Hz) from LPC polynomials ``a`` ``(m, p+1)`` by polynomial roots."""
    m, p1 = a.shape
    p = p1 - 1
    comp = np.zeros((m, p, p))
    comp[:, 0, :] = -a[:, 1:]
    if p > 1:
        comp[:, np.arange(1, p), np.arange(p - 1)] = 1.0
    roots = np.linalg.eigvals(comp)
    ang = np.angle(roots)
    freq = ang * rate / (2 * np.pi)
    mag = np.abs(roots)
    bw = -np.log(np.maximum(mag, 1e-12)) * rate / np.pi
    ok = (ang > 0) & (freq >= MIN_FORMANT_HZ) & (freq <= rate / 2 - 50.0) & (bw <= MAX_BANDWIDTH_HZ)
    f = np.where(ok, freq, np.inf)
    f.sort(axis=1)
    f1 = f[:, 0]
    f2 = f[:, 1] if p > 1 else np.full(m, np.inf)
    f1 = np.where(np.isfinite(f1) & np.isfinite(f2), f1, np.nan)
    f2 = np.where(np.isfinite(f2), f2, np.nan)
    return f1, f2


#: Rows analysed per block: the working set of a block ((rows, nfft) spectra) stays in
#: the CPU cache; 1000 rows at once run at half the speed per row (bench/batch_cost.py).
BLOCK_ROWS = 64


def analyse(windows: FloatArray, sample_rate: int, cutoff: float, order: int) -> FrameFeatures:
    """Features of each window row; see :class:`FrameFeatures`.

    Rows are independent, so any batch (one session's push, or every session's windows
    of a server tick) gives each row the same features; it is worked in blocks of
    :data:`BLOCK_ROWS` rows.
    """
    m = windows.shape[0]
    if m > BLOCK_ROWS:
        return FrameFeatures.concat(
            [
                _analyse(windows[i : i + BLOCK_ROWS], sample_rate, cutoff, order)
                for i in range(0, m, BLOCK_ROWS)
            ]
        )
    return _analyse(windows, sample_rate, cutoff, order)


def _analyse(windows: FloatArray, sample_rate: int, cutoff: float, order: int) -> FrameFeatures:
    m = windows.shape[0]
    win = windows.shape[1] - 1
    if m == 0:
        e = np.zeros(0)
        return FrameFeatures(e, e, e, e, e, e, e, e, np.zeros((0, N_BANDS)))
    window, nfft, kept, lagwin = _plan(win, sample_rate, cutoff, order)
    raw = windows[:, 1:]
    # One FFT call for both spectra: rows 0..m-1 pre-emphasised (§3.1: 1 − 0.97 z⁻¹,
    # then the 32 ms Hamming window) for LPC, rows m..2m-1 as recorded for the cues.
    both = np.empty((2 * m, win))
    np.multiply(raw - PRE_EMPHASIS * windows[:, :-1], window, out=both[:m])
    np.multiply(raw, window, out=both[m:])
    spec = np.fft.rfft(both, nfft, axis=1)
    power2 = spec.real**2 + spec.imag**2
    pw, p0 = power2[:m], power2[m:]
    # Band-limited autocorrelation at the internal rate 2·kept·sr/nfft.
    r = np.fft.irfft(pw[:, : kept + 1], 2 * kept, axis=1)[:, : order + 1] * lagwin
    rate = 2.0 * kept * sample_rate / nfft
    # Levinson and the LPC roots, compiled per row (kernels.py); the eigenvalue path
    # (levinson + formants_from_lpc) for any row whose root iteration did not converge.
    a, f1, f2, ok = kernels.lpc_formants(r, rate, MIN_FORMANT_HZ, MAX_BANDWIDTH_HZ)
    if not ok.all():
        bad = ~ok
        f1[bad], f2[bad] = formants_from_lpc(a[bad], rate)

    # Pitch from the autocorrelation of the LPC residual (the band-limited spectrum
    # whitened by |A|²), so formant ringing does not pass for a pitch period.
    inv = np.fft.rfft(a, 2 * kept, axis=1)
    res = pw[:, : kept + 1] * (inv.real**2 + inv.imag**2)
    ac = np.fft.irfft(res, 2 * kept, axis=1)
    binhz = sample_rate / nfft
    scale = 2.0 / (nfft * float(np.sum(window**2))) * 32768.0**2
    # Power, band energies and the pitch peak, per row (kernels.spectral_cues).
    power, band_power, low_ratio, high_ratio, f0, voicing = kernels.spectral_cues(
        raw,
        p0,
        ac,
        kept,
        int(LOW_BAND_HZ / binhz),
        int(HIGH_BAND_HZ / binhz),
        int(np.ceil(BAND_LO_HZ / binhz)),
        max(2, int(rate / F0_MAX)),
        min(kept - 2, int(rate / F0_MIN)),
        rate,
        scale,
        VOICING_MIN,
    )
    bands = np.log10(p0 @ _mel_matrix(nfft, sample_rate) * scale + 1.0)
    return FrameFeatures(f1, f2, power, band_power, low_ratio, high_ratio, f0, voicing, bands)
