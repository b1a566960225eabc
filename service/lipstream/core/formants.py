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


def band_edges() -> FloatArray:
    """The mel bands' corner frequencies (Hz), ``(N_BANDS + 2,)``: band ``b`` rises from
    ``edges[b]`` to its peak at ``edges[b + 1]`` and falls to ``edges[b + 2]``."""

    def mel(f: FloatArray | float) -> FloatArray:
        return np.asarray(2595.0 * np.log10(1.0 + np.asarray(f) / 700.0))

    edges_mel = np.linspace(mel(BANDS_HZ[0]), mel(BANDS_HZ[1]), N_BANDS + 2)
    edges: FloatArray = 700.0 * (10 ** (edges_mel / 2595.0) - 1.0)
    return edges


@lru_cache(maxsize=32)
def _mel_matrix(nfft: int, sample_rate: int) -> FloatArray:
    """Triangular mel filters, shape ``(nfft // 2 + 1, N_BANDS)``."""
    edges = band_edges()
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


@dataclass(frozen=True, slots=True)
class Plan:
    """What the analysis of one (window, rate, cut-off, order) needs, computed once.

    window: the Hamming window; nfft: the FFT size (≥ 2 · win, so the autocorrelation
    is linear, not circular); kept: bins up to the LPC cut-off; lagwin: the LPC lag
    window; cos_tab: ``cos(π k l / kept)``, shape ``(kept + 1, order + 1)`` (bins by lags:
    the inverse FFT of the kept bins, for the few lags LPC needs); mel, mel_lo, mel_hi:
    the mel filters as ``(N_BANDS, nfft // 2 + 1)`` and the bin range where each is
    nonzero; rate: the internal rate (Hz); ints, floats: the bin limits, pitch lags and
    constants of ``kernels.analyse_rows``.
    """

    window: FloatArray
    nfft: int
    kept: int
    lagwin: FloatArray
    cos_tab: FloatArray
    mel: FloatArray
    mel_lo: npt.NDArray[np.int64]
    mel_hi: npt.NDArray[np.int64]
    rate: float
    ints: npt.NDArray[np.int64]
    floats: FloatArray


@lru_cache(maxsize=32)
def _plan(win: int, sample_rate: int, cutoff: float, order: int) -> Plan:
    window = np.hamming(win)
    nfft = 1 << int(np.ceil(np.log2(2 * win)))
    kept = int(np.floor(cutoff / sample_rate * nfft))
    internal_rate = 2.0 * kept * sample_rate / nfft
    # Gaussian lag window (60 Hz) against pitch-harmonic bias in high voices, and a
    # -40 dB white-noise floor (1 + 1e-4 on r[0]) so Levinson stays stable.
    lags = np.arange(order + 1)
    lagwin = np.exp(-0.5 * (2 * np.pi * 60.0 * lags / internal_rate) ** 2)
    lagwin[0] *= 1.0 + 1e-4
    cos_tab = np.cos(np.pi * np.outer(np.arange(kept + 1), lags) / kept)
    mel = np.ascontiguousarray(_mel_matrix(nfft, sample_rate).T)
    nonzero = mel > 0
    mel_lo = np.where(nonzero.any(axis=1), nonzero.argmax(axis=1), 0).astype(np.int64)
    last = mel.shape[1] - nonzero[:, ::-1].argmax(axis=1)
    mel_hi = np.where(nonzero.any(axis=1), last, 0).astype(np.int64)
    binhz = sample_rate / nfft
    ints = np.array(
        [
            int(LOW_BAND_HZ / binhz),
            int(HIGH_BAND_HZ / binhz),
            int(np.ceil(BAND_LO_HZ / binhz)),
            max(2, int(internal_rate / F0_MAX)),
            min(kept - 2, int(internal_rate / F0_MIN)),
        ],
        dtype=np.int64,
    )
    scale = 2.0 / (nfft * float(np.sum(window**2))) * 32768.0**2
    floats = np.array([internal_rate, scale, VOICING_MIN, MIN_FORMANT_HZ, MAX_BANDWIDTH_HZ])
    return Plan(
        window, nfft, kept, lagwin, cos_tab, mel, mel_lo, mel_hi, internal_rate, ints, floats
    )


def internal_rate(sample_rate: int, win: int, cutoff: float, order: int) -> float:
    """The rate (Hz) at which LPC sees the band-limited frame."""
    return _plan(win, sample_rate, cutoff, order).rate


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


#: The plan a batch of windows is analysed with: (sample rate, window length, LPC
#: cut-off Hz, LPC order), :func:`analyse`'s arguments and the windows' width. Windows of
#: one key can be stacked into one call (``lipstream.core.batch``).
AnalysisKey = tuple[int, int, float, int]


def analyse(windows: FloatArray, sample_rate: int, cutoff: float, order: int) -> FrameFeatures:
    """Features of each window row; see :class:`FrameFeatures`.

    Rows are independent (the kernel works one row at a time, the row's data in the CPU
    cache), so any batch (one session's push, or every session's windows of a server
    tick) gives each row the same features.
    """
    m = windows.shape[0]
    win = windows.shape[1] - 1
    if m == 0:
        e = np.zeros(0)
        return FrameFeatures(e, e, e, e, e, e, e, e, np.zeros((0, N_BANDS)))
    plan = _plan(win, sample_rate, cutoff, order)
    # The whole analysis per row, compiled (kernels.analyse_rows): pre-emphasis (§3.1:
    # 1 − 0.97 z⁻¹) and the 32 ms Hamming window, the spectra, LPC on the band-limited
    # autocorrelation at the internal rate, the roots, pitch, power and band energies.
    feats, bands, ok, a = kernels.analyse_rows(
        windows,
        plan.window,
        PRE_EMPHASIS,
        plan.nfft,
        plan.kept,
        plan.lagwin,
        plan.cos_tab,
        plan.ints,
        plan.floats,
        plan.mel,
        plan.mel_lo,
        plan.mel_hi,
    )
    f1, f2 = feats[0], feats[1]
    if not ok.all():  # the eigenvalue path for rows whose root iteration did not converge
        bad = ~ok
        f1[bad], f2[bad] = formants_from_lpc(a[bad], plan.rate)
    power, band_power, low_ratio, high_ratio, f0, voicing = feats[2:]
    return FrameFeatures(f1, f2, power, band_power, low_ratio, high_ratio, f0, voicing, bands)
