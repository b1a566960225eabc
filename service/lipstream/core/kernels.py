"""Compiled per-row loops of the engine (numba), where numpy pays per call, not per row.

``analyse_rows`` is the whole per-frame analysis of ``formants.py``: both spectra from
one complex FFT per frame (DUCC0's transforms called from compiled code, by rocket-fft's
``lowlevel``), the band-limited LPC autocorrelation, Levinson, the LPC roots, pitch,
power and the band energies, worked one row at a time while the row is in the CPU
cache.  The LPC roots come from the Aberth–Ehrlich iteration, which finds all roots of
the degree-``p`` polynomial at once and converges in about 7 sweeps for LPC
polynomials, in place of the companion-matrix eigenvalues (``formants.levinson`` +
``formants.formants_from_lpc``, kept as the reference and the fallback).
``tests/core/test_kernels.py`` checks the kernel against a plain numpy implementation of
the same analysis (F1/F2 to 1e-6 Hz, the rest to 1e-9) at every allowed rate, order and
cut-off.  A row whose root iteration has not converged in :data:`MAX_SWEEPS` sweeps is
flagged, and the caller takes the eigenvalue path for it.
``viseme_cues`` computes the viseme cues (the tracker's recursion is compiled beside its
stage, in ``tracker.py``, its state one record of ``tracker.STATE``);
``labial_push`` is D11's per-frame stage (``labial.LabialStage``, compiled; its state and
model are named records, ``labial.STATE`` and ``labial.MODEL``, not slots), which
``level_keys_labial`` runs before the key rule in the same call.

The functions are compiled on first use (about 20 s of CPU for all of them, one after another;
``lipstream.server.warmup`` compiles them in parallel where it can) and cached on disk
(numba ``cache=True``: ``NUMBA_CACHE_DIR`` if set, else a writable ``__pycache__`` next to
this file, else ``~/.cache/numba``; loading the cache takes under a second).  Where none
is writable they are compiled in memory at each start (:data:`CACHED` is False).
:func:`lipstream.core.warm.warm_up` compiles them up front, so that a server does not stall
its first session.
"""

from __future__ import annotations

import contextlib
import math
import sys
from collections.abc import Callable, Iterator
from typing import Any, TypeVar, cast

import numba
import numpy as np
import numpy.typing as npt


@contextlib.contextmanager
def hidden(module: str) -> Iterator[None]:
    """Within the block ``import module`` fails as if it were not installed (None in
    ``sys.modules``); nothing changes where it is imported already. For libraries that
    import a companion only because it is there, one the kernels do not use and whose
    import costs a start a noticeable time (here and :func:`lipstream.core.warm.load_numba`).
    ``sys.modules`` is the process's: only where no other thread imports (the server's
    warm-up runs before it starts any)."""
    if module in sys.modules:
        yield
        return
    sys.modules[module] = None  # type: ignore[assignment]
    try:
        yield
    finally:
        if sys.modules.get(module, 0) is None:
            del sys.modules[module]


# rocket-fft's package also registers numba versions of scipy.fft's functions, importing
# scipy.fft for them (and scipy.special with it: about 0.2 s of a start, more on a busy
# machine) whenever it can. The kernels call only its ``lowlevel`` transforms, so scipy.fft
# is hidden while it is imported (rocket-fft takes that for "no SciPy"). Where scipy.fft
# is imported already, nothing changes; the compiled code is the same either way.
with hidden("scipy.fft"):
    from rocket_fft import lowlevel  # FFTs inside numba-compiled code

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

F = TypeVar("F", bound=Callable[..., Any])

#: Aberth sweeps before a row is handed to the eigenvalue fallback.
MAX_SWEEPS = 60
#: A root is final once its correction is below this (relative to its magnitude).
ROOT_TOL = 1e-13
#: Reflection coefficients are clipped to this magnitude, as in formants.levinson.
MAX_REFLECTION = 0.9999


#: Whether the kernels are cached on disk (False: no writable cache directory was found,
#: e.g. a read-only install without NUMBA_CACHE_DIR; they compile in memory at each start).
CACHED = True


def _jit(f: F, **options: Any) -> F:
    global CACHED
    try:
        return cast(F, numba.njit(cache=True, nogil=True, **options)(f))
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        CACHED = False
        return cast(F, numba.njit(nogil=True, **options)(f))


def _jit_numpy_errors(f: F) -> F:
    """:func:`_jit` with numpy's float semantics (x / 0 → inf or NaN instead of
    ZeroDivisionError), for loops that check finiteness themselves: without the check
    per division the loops vectorise."""
    return _jit(f, error_model="numpy")


@_jit
def _levinson_row(r: FloatArray, a: FloatArray, prev: FloatArray) -> None:
    """One row of formants.levinson: ``r`` (p+1,) → ``a`` (p+1,), in place; ``prev``
    (p+1,) is scratch."""
    p = a.shape[0] - 1
    a[:] = 0.0
    a[0] = 1.0
    err = r[0]
    if not err > 0.0:
        return
    for i in range(1, p + 1):
        acc = r[i]
        for k in range(1, i):
            acc += a[k] * r[i - k]
        k_i = -acc / err
        k_i = min(MAX_REFLECTION, max(-MAX_REFLECTION, k_i))
        for k in range(1, i):
            prev[k] = a[k]
        for k in range(1, i):
            a[k] = prev[k] + k_i * prev[i - k]
        a[i] = k_i
        err = err * (1.0 - k_i * k_i)


@_jit_numpy_errors
def _aberth_row(a: FloatArray, zr: FloatArray, zi: FloatArray, scratch: FloatArray) -> bool:
    """All roots of ``z^p + a[1] z^(p-1) + … + a[p]`` into ``zr + j·zi`` (p,).

    Aberth–Ehrlich iteration in its simultaneous (Jacobi) form: each sweep evaluates
    the polynomial, its derivative and the repulsion sums at every current root, then
    moves every root not yet final (a root is final once its correction is below
    :data:`ROOT_TOL`, relative, as in the sequential form); the real and imaginary parts
    live in separate arrays and the inner loops run across the roots, so they vectorise.
    ``scratch`` (6, p).  True once every root is final, False if the sweeps run out or
    a value is not finite (coinciding estimates).
    """
    p = a.shape[0] - 1
    pr, pi, dr, di, sr, si = scratch[0], scratch[1], scratch[2], scratch[3], scratch[4], scratch[5]
    final = np.zeros(p, dtype=np.bool_)
    for k in range(p):
        # Start on a circle inside the unit circle (LPC roots are), off the real axis.
        ang = 2.0 * math.pi * (k + 0.25) / p + 0.4
        zr[k] = 0.9 * math.cos(ang)
        zi[k] = 0.9 * math.sin(ang)
    for _ in range(MAX_SWEEPS):
        # p(z) and p'(z) by Horner, at every root at once.
        for k in range(p):
            pr[k] = 1.0
            pi[k] = 0.0
            dr[k] = 0.0
            di[k] = 0.0
        for j in range(1, p + 1):
            aj = a[j]
            for k in range(p):
                xr = zr[k]
                xi = zi[k]
                ndr = dr[k] * xr - di[k] * xi + pr[k]
                ndi = dr[k] * xi + di[k] * xr + pi[k]
                pr_k = pr[k] * xr - pi[k] * xi + aj
                pi[k] = pr[k] * xi + pi[k] * xr
                pr[k] = pr_k
                dr[k] = ndr
                di[k] = ndi
        # s_k = Σ_{j≠k} 1 / (z_k − z_j).
        for k in range(p):
            sr[k] = 0.0
            si[k] = 0.0
        for j in range(p):
            for k in range(p):
                if j != k:
                    ddr = zr[k] - zr[j]
                    ddi = zi[k] - zi[j]
                    iq = 1.0 / (ddr * ddr + ddi * ddi)
                    sr[k] += ddr * iq
                    si[k] -= ddi * iq
        # w_k = (p/p') / (1 − (p/p') · s_k); z_k −= w_k, for the roots not yet final.
        done = True
        finite = True
        for k in range(p):
            if final[k]:
                continue
            q = dr[k] * dr[k] + di[k] * di[k]
            rr = (pr[k] * dr[k] + pi[k] * di[k]) / q
            ri = (pi[k] * dr[k] - pr[k] * di[k]) / q
            er = 1.0 - (rr * sr[k] - ri * si[k])
            ei = -(rr * si[k] + ri * sr[k])
            qe = er * er + ei * ei
            wr = (rr * er + ri * ei) / qe
            wi = (ri * er - rr * ei) / qe
            zr[k] -= wr
            zi[k] -= wi
            step = wr * wr + wi * wi
            size = max(1.0, zr[k] * zr[k] + zi[k] * zi[k])
            if step < ROOT_TOL * ROOT_TOL * size:
                final[k] = True
            else:
                done = False  # (also where step is NaN)
            finite = finite and math.isfinite(zr[k]) and math.isfinite(zi[k])
        if not finite:
            return False
        if done:
            return True
    return False


@_jit
def _pick_formants(
    zr: FloatArray, zi: FloatArray, rate: float, min_hz: float, max_bw_hz: float
) -> tuple[float, float]:
    """F1, F2 (Hz) from the LPC roots ``zr + j·zi``, as formants.formants_from_lpc (NaN,
    NaN where fewer than two roots are resonances)."""
    lo1 = math.inf
    lo2 = math.inf
    nyq_lim = rate / 2.0 - 50.0
    for k in range(zr.shape[0]):
        ang = math.atan2(zi[k], zr[k])
        if not ang > 0.0:
            continue
        freq = ang * rate / (2.0 * math.pi)
        bw = -math.log(max(math.hypot(zr[k], zi[k]), 1e-12)) * rate / math.pi
        if freq >= min_hz and freq <= nyq_lim and bw <= max_bw_hz:
            if freq < lo1:
                lo2 = lo1
                lo1 = freq
            elif freq < lo2:
                lo2 = freq
    if math.isfinite(lo2):
        return lo1, lo2
    return math.nan, math.nan


@_jit
def analyse_rows(
    windows: FloatArray,
    window: FloatArray,
    pre: float,
    nfft: int,
    kept: int,
    lagwin: FloatArray,
    cos_tab: FloatArray,
    ints: npt.NDArray[np.int64],
    floats: FloatArray,
    mel: FloatArray,
    mel_lo: npt.NDArray[np.int64],
    mel_hi: npt.NDArray[np.int64],
) -> tuple[FloatArray, FloatArray, BoolArray, FloatArray]:
    """The whole per-frame analysis of formants.py, one window row at a time.

    ``windows`` (m, win + 1): column 0 is the sample before the window (for the
    pre-emphasis 1 − ``pre`` z⁻¹).  Per row, in the CPU cache:

    1. the pre-emphasised and the recorded frame, Hamming-windowed (``window``), as the
       real and imaginary parts of one complex FFT of ``nfft`` points, and their two
       power spectra from it;
    2. LPC: the autocorrelation of the power spectrum's first ``kept + 1`` bins (the
       frame band-limited to the cut-off, at the internal rate 2 · kept · sr / nfft)
       for lags ``0..p``, times ``lagwin`` (p + 1 values); Levinson; the roots by
       Aberth–Ehrlich; F1/F2 (:func:`_pick_formants`);
    3. pitch: the autocorrelation of the LPC residual (the band-limited spectrum times
       |A|²), its highest interior local maximum in lags ``lag_lo .. lag_hi``;
    4. power (time domain), band power, low/high ratios and the mel band energies from
       the recorded frame's power spectrum.

    ``cos_tab`` (kept + 1, p + 1): ``cos(π k l / kept)``, for the autocorrelations of
    step 2 and |A|² of step 3 as cosine sums over the kept bins (p + 1 terms each,
    where an inverse FFT would compute 2 · kept).
    ``ints`` = (lo, hi, band_lo, lag_lo, lag_hi) bins and lags (formants.py names them);
    ``floats`` = (rate, scale, voicing_min, min_hz, max_bw_hz); ``mel`` (bands,
    nfft/2+1) with each band nonzero only on bins ``mel_lo[b] .. mel_hi[b] - 1``.

    Returns ``feats`` (8, m): f1, f2, power, band_power, low_ratio, high_ratio, f0,
    voicing; ``bands`` (m, bands); ``ok`` (m,): False where the root iteration did not
    converge (f1/f2 are NaN there, the caller recomputes them from ``a``); ``a`` (m, p+1).
    """
    m = windows.shape[0]
    win = window.shape[0]
    p = lagwin.shape[0] - 1
    nbin = nfft // 2 + 1
    nb = mel.shape[0]
    lo, hi, band_lo, lag_lo, lag_hi = ints[0], ints[1], ints[2], ints[3], ints[4]
    rate, scale, voicing_min, min_hz, max_bw = floats[0], floats[1], floats[2], floats[3], floats[4]
    if windows.shape[1] != win + 1 or nfft < 2 * win or ints.shape[0] != 5 or floats.shape[0] != 5:
        raise ValueError("analyse_rows: inconsistent shapes")  # numba does not check bounds
    if not (0 < lo <= kept < nbin and p + 1 <= kept and band_lo >= 0):
        raise ValueError("analyse_rows: band range outside the spectrum")
    if not (lag_lo >= 2 and lag_hi + 1 < 2 * kept):
        raise ValueError("analyse_rows: pitch lags outside the residual autocorrelation")
    if mel.shape[1] != nbin or mel_lo.shape[0] != nb or mel_hi.shape[0] != nb:
        raise ValueError("analyse_rows: inconsistent shapes")
    if cos_tab.shape[0] != kept + 1 or cos_tab.shape[1] != p + 1:
        raise ValueError("analyse_rows: inconsistent shapes")
    for b in range(nb):
        if not (0 <= mel_lo[b] <= mel_hi[b] <= nbin):
            raise ValueError("analyse_rows: mel band range outside the spectrum")
    feats = np.empty((8, m))
    bands = np.empty((m, nb))
    ok = np.ones(m, dtype=np.bool_)
    a = np.empty((m, p + 1))
    # Both frames of a row in one complex FFT: pre-emphasised as the real part, as
    # recorded as the imaginary part, zero-padded to nfft (so the autocorrelations below
    # are linear).  One 1-D transform per row, so a row's values do not depend on the
    # rows batched with it (a batched transform runs some rows in SIMD lanes and the
    # rest in scalar code, which round differently): chunk invariance.
    both = np.zeros(nfft, dtype=np.complex128)
    row = np.empty(nfft, dtype=np.complex128)
    residual = np.zeros(kept + 1, dtype=np.complex128)
    ac = np.empty(2 * kept)
    axis = np.zeros(1, dtype=np.int64)
    pw = np.empty(kept + 1)
    p0 = np.empty(nbin)
    r = np.empty(p + 1)
    ca = np.empty(p + 1)
    prev = np.empty(p + 1)
    zr = np.empty(p)
    zi = np.empty(p)
    scratch = np.empty((6, p))
    inv_n = 1.0 / (2.0 * kept)
    for i in range(m):
        acc = 0.0
        for k in range(win):
            x = windows[i, k + 1]
            both[k] = complex((x - pre * windows[i, k]) * window[k], x * window[k])
            acc += x * x
        feats[2, i] = acc / win * (32768.0 * 32768.0)
        lowlevel.c2c(both, row, axis, True, 1.0, 1)

        # The two power spectra: with Z = FFT(x + j·y) of real x, y, X[k] = (Z[k] +
        # conj Z[N−k]) / 2 and Y[k] = (Z[k] − conj Z[N−k]) / 2j.
        for k in range(nbin):
            zk = row[k]
            zn = row[nfft - k if k > 0 else 0]
            xr = zk.real + zn.real
            xi = zk.imag - zn.imag
            yr = zk.imag + zn.imag
            yi = zk.real - zn.real
            p0[k] = 0.25 * (yr * yr + yi * yi)
            if k <= kept:
                pw[k] = 0.25 * (xr * xr + xi * xi)

        # LPC on the band-limited autocorrelation: lags 0..p of irfft(pw, 2 · kept), as
        # a cosine sum (the inner loop runs over the lags, so it vectorises).
        for lag in range(p + 1):
            r[lag] = pw[0] + pw[kept] * cos_tab[kept, lag]
        for k in range(1, kept):
            w2 = 2.0 * pw[k]
            for lag in range(p + 1):
                r[lag] += w2 * cos_tab[k, lag]
        for lag in range(p + 1):
            r[lag] *= inv_n * lagwin[lag]
        ai = a[i]
        _levinson_row(r, ai, prev)
        feats[0, i] = math.nan
        feats[1, i] = math.nan
        if r[0] > 0.0:  # (digital silence: A(z) = 1, no resonance)
            if p >= 2 and _aberth_row(ai, zr, zi, scratch):
                feats[0, i], feats[1, i] = _pick_formants(zr, zi, rate, min_hz, max_bw)
            else:
                ok[i] = False

        # The LPC residual's power spectrum, pw · |A|² at the kept bins, with
        # |A|² = c_0 + 2 Σ_l c_l cos(π l k / kept) and c_l the autocorrelation of a.
        for lag in range(p + 1):
            c = 0.0
            for n in range(p + 1 - lag):
                c += ai[n] * ai[n + lag]
            ca[lag] = c if lag == 0 else 2.0 * c
        for k in range(kept + 1):
            mag = ca[0]
            for lag in range(1, p + 1):
                mag += ca[lag] * cos_tab[k, lag]
            residual[k] = pw[k] * mag

        # Band energies of the recorded frame.
        low = 0.0
        for k in range(1, lo + 1):
            low += p0[k]
        cut = low
        for k in range(lo + 1, kept + 1):
            cut += p0[k]
        band = 0.0
        for k in range(band_lo, kept + 1):
            band += p0[k]
        total = cut
        for k in range(kept + 1, nbin):
            total += p0[k]
        feats[4, i] = low / (cut + 1e-20)
        feats[3, i] = band * scale
        feats[5, i] = 0.0
        if hi < nbin:
            high = 0.0
            for k in range(hi, nbin):
                high += p0[k]
            feats[5, i] = high / (total + 1e-20)
        for b in range(nb):
            e = 0.0
            for k in range(mel_lo[b], mel_hi[b]):
                e += p0[k] * mel[b, k]
            bands[i, b] = math.log10(e * scale + 1.0)

        # Pitch: the highest interior local maximum of the residual's autocorrelation.
        lowlevel.c2r(residual, ac, axis, False, inv_n, 1)
        norm = max(ac[0], 1e-20)
        best = -np.inf
        best_lag = 0
        for lag in range(lag_lo, lag_hi + 1):
            v = ac[lag] / norm
            if v > ac[lag - 1] / norm and v >= ac[lag + 1] / norm and v > best:
                best = v
                best_lag = lag
        v = max(best, 0.0)
        feats[7, i] = v
        feats[6, i] = rate / best_lag if v > voicing_min else math.nan

    return feats, bands, ok, a


#: Columns of ``viseme_cues``'s per-frame input.
(
    V_POWER_DB,
    V_LEVEL_DB,
    V_FLOOR_DB,
    V_F1,
    V_F2,
    V_LOW_RATIO,
    V_HIGH_RATIO,
    V_VOICING,
    V_F0,
    V_CLOSURE,
    V_SILENCE,
    V_PERIOD,
) = range(12)
VISEME_FIELDS = 12
#: Slots of the speaker state (visemes.SpeakerNorm) and of ``viseme_cues``'s constants.
N_LF1, N_LF2, N_LF0, N_FORMANT, N_PITCH, N_BANDS_SEEN = range(6)
(
    K_REL_LEVEL_MIN,
    K_DB_SCALE,
    K_OVER_FLOOR_MAX,
    K_LOG_REF_F1,
    K_LOG_REF_F2,
    K_BAND_SHAPE_MIN,
    K_BAND_SHAPE_SCALE,
    K_BAND_REL_MAX,
    K_MEMORY,
) = range(9)
VISEME_CONSTS = 9


@_jit
def viseme_cues(
    fields: FloatArray,
    bands: FloatArray,
    norm: FloatArray,
    norm_bands: FloatArray,
    consts: FloatArray,
    n_cues: int,
) -> FloatArray:
    """``visemes.SpeakerNorm.update`` then ``visemes.frame_cues`` for ``n`` frames in order.

    ``fields`` (n, VISEME_FIELDS) per frame (V_* columns; closure/silence as 0/1, period
    0 vowel / 1 consonant / 2 voiceless), ``bands`` (n, B) log10 band energies (B = 0:
    none, no band cues); the speaker state ``norm`` (N_* slots; ``N_BANDS_SEEN`` = 0 until
    the first speech frame) and ``norm_bands`` (≥ B) are updated in place.  Returns the
    cue vectors (n, n_cues).
    """
    n, nb = bands.shape
    # numba does not check bounds: the shapes are checked here, once.
    if (
        fields.shape[0] != n
        or fields.shape[1] < VISEME_FIELDS
        or norm_bands.shape[0] < nb
        or norm.shape[0] < 6
        or consts.shape[0] < VISEME_CONSTS
        or n_cues < 18 + 2 * nb
    ):
        raise ValueError("viseme_cues: inconsistent shapes")
    out = np.zeros((n, n_cues))
    memory = consts[K_MEMORY]
    for i in range(n):
        fr = fields[i]
        per = int(fr[V_PERIOD])
        f1, f2, f0 = fr[V_F1], fr[V_F2], fr[V_F0]
        # --- the speaker state at this frame
        if fr[V_SILENCE] == 0.0:
            if nb > 0 and per != 2:
                if norm[N_BANDS_SEEN] == 0.0:
                    for k in range(nb):
                        norm_bands[k] = bands[i, k]
                    norm[N_BANDS_SEEN] = 1.0
                else:
                    cnt = min(norm[N_BANDS_SEEN] + 1.0, memory)
                    norm[N_BANDS_SEEN] = cnt
                    for k in range(nb):
                        norm_bands[k] = norm_bands[k] + (bands[i, k] - norm_bands[k]) / cnt
            if per == 0:
                if math.isfinite(f1) and math.isfinite(f2) and f1 > 0 and f2 > 0:
                    norm[N_FORMANT] = min(norm[N_FORMANT] + 1.0, memory)
                    w = 1.0 / norm[N_FORMANT]
                    norm[N_LF1] += w * (math.log(f1) - norm[N_LF1])
                    norm[N_LF2] += w * (math.log(f2) - norm[N_LF2])
                if math.isfinite(f0) and f0 > 0:
                    norm[N_PITCH] = min(norm[N_PITCH] + 1.0, memory)
                    norm[N_LF0] += (math.log(f0) - norm[N_LF0]) / norm[N_PITCH]
        # --- the cues
        v = out[i]
        dbs = consts[K_DB_SCALE]
        rel = fr[V_POWER_DB] - fr[V_LEVEL_DB]
        v[0] = min(0.0, max(consts[K_REL_LEVEL_MIN], rel)) / dbs
        v[1] = min(consts[K_OVER_FLOOR_MAX], max(0.0, fr[V_POWER_DB] - fr[V_FLOOR_DB])) / dbs
        if math.isfinite(f1) and math.isfinite(f2) and f1 > 0 and f2 > 0:
            l1, l2 = math.log(f1), math.log(f2)
            v[2] = 1.0
            v[3] = l1 - consts[K_LOG_REF_F1]
            v[4] = l2 - consts[K_LOG_REF_F2]
            v[5] = l1 - norm[N_LF1]
            v[6] = l2 - norm[N_LF2]
        lr, hr, vo = fr[V_LOW_RATIO], fr[V_HIGH_RATIO], fr[V_VOICING]
        v[7] = lr if math.isfinite(lr) else 0.0
        v[8] = hr if math.isfinite(hr) else 0.0
        v[9] = vo if math.isfinite(vo) else 0.0
        if math.isfinite(f0) and f0 > 0:
            v[10] = 1.0
            v[11] = math.log(f0) - norm[N_LF0]
        v[12] = fr[V_CLOSURE]
        v[13] = fr[V_SILENCE]
        v[14] = 1.0 if per == 0 else 0.0
        v[15] = 1.0 if per == 1 else 0.0
        v[16] = 1.0 if per == 2 else 0.0
        if nb == 0:
            continue  # no band energies: the band cues stay 0, as in frame_cues
        top = bands[i, 0]
        for k in range(1, nb):
            top = max(top, bands[i, k])
        v[17] = (10.0 * top - fr[V_LEVEL_DB]) / dbs
        shape_min, shape_scale, rel_max = (
            consts[K_BAND_SHAPE_MIN],
            consts[K_BAND_SHAPE_SCALE],
            consts[K_BAND_REL_MAX],
        )
        for k in range(nb):
            v[18 + k] = min(max(bands[i, k] - top, shape_min), 0.0) / shape_scale
        if norm[N_BANDS_SEEN] > 0.0:
            for k in range(nb):
                r = bands[i, k] - norm_bands[k]
                v[18 + nb + k] = min(max(r, -rel_max), rel_max) / shape_scale
    return out


# ------------------------------------------------------------------ ELT stage
#: numpy sums up to this many values with 8 accumulators, longer runs pairwise in halves;
#: :func:`_numpy_sum` replicates the first case only (smoothing windows are ≤ 15 frames).
PAIRWISE_BLOCK = 128


@_jit
def _numpy_sum(a: FloatArray, lo: int, hi: int) -> float:
    """``a[lo:hi].sum()`` added in numpy's order (its ``pairwise_sum`` for ``n ≤ 128``:
    a plain loop below 8 values, else 8 interleaved partial sums, combined as a tree,
    then the remainder), so that the floats are identical to ``np.mean``'s.

    Both returns go through ``float()``: numpy's stubs (2.4) type an element of a
    float64 array as ``Any``, and mypy from 2.5 on lets an ``Any`` assigned to ``res``
    replace its declared ``float`` (2.4.1 kept it), so the type is stated where the value
    leaves; compiled, ``float()`` of a float64 is that float64 (no rounding)."""
    n = hi - lo
    res: float = 0.0
    if n < 8:
        for i in range(lo, hi):
            res += a[i]
        return float(res)
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - n % 8:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return float(res)


#: Columns of an ELT frame's fields (``elt_push``'s buffer and output, ``level_keys``'s
#: input), in the order of ``lipheight.EltFrame``'s fields after ``index``: the smoothed
#: height, closure and silence (0/1), Table 1 period, F1, F2, band power (dB), low and
#: high band ratios, F0, voicing, speech level and noise floor (dB).
(
    E_HEIGHT,
    E_CLOSURE,
    E_SILENCE,
    E_PERIOD,
    E_F1,
    E_F2,
    E_POWER_DB,
    E_LOW_RATIO,
    E_HIGH_RATIO,
    E_F0,
    E_VOICING,
    E_LEVEL_DB,
    E_FLOOR_DB,
) = range(13)
ELT_FIELDS = 13
#: Slots of ``elt_push``'s state: 100 Hz frames held in the buffer, the 100 Hz index of
#: the first one, the next output frame.
ES_HELD, ES_BASE, ES_NEXT_OUT = range(3)
ELT_STATE = 3


@_jit
def elt_push(
    buf: FloatArray,
    band_buf: npt.NDArray[np.float32],
    state: npt.NDArray[np.int64],
    params: npt.NDArray[np.int64],
    final_total: int,
    height: FloatArray,
    closure: BoolArray,
    silence: BoolArray,
    period: npt.NDArray[np.int64],
    f1: FloatArray,
    f2: FloatArray,
    power_db: FloatArray,
    low_ratio: FloatArray,
    high_ratio: FloatArray,
    f0: FloatArray,
    voicing: FloatArray,
    level_db: FloatArray,
    floor_db: FloatArray,
    bands: FloatArray,
) -> tuple[FloatArray, npt.NDArray[np.float32], FloatArray, npt.NDArray[np.float32]]:
    """``lipheight.EltStage.push``: add ``m`` 100 Hz frames, return the output frames due.

    ``buf`` (ELT_FIELDS, cap) and ``band_buf`` (cap, B, float32: the bands are stored
    rounded as numpy's ``astype(np.float32)`` rounds) hold the frames ``base ..
    base + held - 1`` (``state``: ES_* slots, updated in place; ``cap`` ≥ held + m).
    ``params``: fps, the analysis rate (100), the smoothing half-width, the cue
    half-width ``a`` and the reach ``max(half, a)``.  Output frame ``i`` (from
    ``next_out``) reads 100 Hz frame ``j = floor(rate · i / fps)``: the mean of the
    heights ``j ± half`` (in numpy's summation order, so it equals ``np.mean``), whether
    any frame of ``j ± a`` is closed and whether all of them are silent, and frame
    ``j``'s other fields.  Without ``final_total`` (< 0) it is due once frame
    ``j + reach`` is held; with it, every ``i < final_total``, ``j`` and the
    neighbourhoods clipped to the frames there are.  Frames no later output reads are
    then dropped.  Returns the fields (n, ELT_FIELDS) and the bands (n, B, float32) of
    the ``n`` output frames, then those of their sub-frames (n, P, ELT_FIELDS) and (n, P,
    B): with ``params[5]`` = P phases (absent: none), output frame ``i``'s sub-frame
    ``d`` (1 .. P) is the frame it would be if it read 100 Hz frame ``max(0, j - d)``
    (D11 listens for a closure between two output frames: ``labial.SUBFRAMES``).
    """
    m = height.shape[0]
    nb = bands.shape[1]
    held, base, next_out = state[ES_HELD], state[ES_BASE], state[ES_NEXT_OUT]
    fps, rate, half, cue, reach = params[0], params[1], params[2], params[3], params[4]
    phases = params[5] if params.shape[0] > 5 else 0
    # numba does not check bounds: the shapes are checked here, once.
    if (
        buf.shape[0] != ELT_FIELDS
        or held < 0
        or base < 0
        or next_out < 0
        or buf.shape[1] < held + m
        or band_buf.shape[0] < buf.shape[1]
        or band_buf.shape[1] != nb
        or bands.shape[0] != m
        or closure.shape[0] != m
        or silence.shape[0] != m
        or period.shape[0] != m
        or f1.shape[0] != m
        or f2.shape[0] != m
        or power_db.shape[0] != m
        or low_ratio.shape[0] != m
        or high_ratio.shape[0] != m
        or f0.shape[0] != m
        or voicing.shape[0] != m
        or level_db.shape[0] != m
        or floor_db.shape[0] != m
        or params.shape[0] < 5
        or phases < 0
        or fps <= 0
        or half < 0
        or cue < 0
        or reach < max(half, cue)
        or 2 * half + 1 > PAIRWISE_BLOCK
    ):
        raise ValueError("elt_push: inconsistent shapes or parameters")
    for q in range(m):
        c = held + q
        buf[E_HEIGHT, c] = height[q]
        buf[E_CLOSURE, c] = 1.0 if closure[q] else 0.0
        buf[E_SILENCE, c] = 1.0 if silence[q] else 0.0
        buf[E_PERIOD, c] = period[q]
        buf[E_F1, c] = f1[q]
        buf[E_F2, c] = f2[q]
        buf[E_POWER_DB, c] = power_db[q]
        buf[E_LOW_RATIO, c] = low_ratio[q]
        buf[E_HIGH_RATIO, c] = high_ratio[q]
        buf[E_F0, c] = f0[q]
        buf[E_VOICING, c] = voicing[q]
        buf[E_LEVEL_DB, c] = level_db[q]
        buf[E_FLOOR_DB, c] = floor_db[q]
        for k in range(nb):
            band_buf[c, k] = bands[q, k]
    held += m
    n = base + held
    n_out = 0
    while True:
        i = next_out + n_out
        j = rate * i // fps
        if final_total < 0:
            if j + reach >= n:
                break
        elif i >= final_total:
            break
        n_out += 1
    out = np.empty((n_out, ELT_FIELDS))
    out_bands = np.empty((n_out, nb), np.float32)
    sub = np.empty((n_out, phases, ELT_FIELDS))
    sub_bands = np.empty((n_out, phases, nb), np.float32)
    hs = buf[E_HEIGHT]
    for q in range(n_out):
        j_out = min(rate * (next_out + q) // fps, n - 1)
        for d in range(phases + 1):
            j = max(0, j_out - d)
            lo = max(0, j - half) - base
            hi = min(n, j + half + 1) - base
            clo = max(0, j - cue) - base
            chi = min(n, j + cue + 1) - base
            if j < base or lo < 0 or clo < 0:
                raise ValueError("elt_push: a frame it needs is no longer held")
            k = j - base
            row = out[q] if d == 0 else sub[q, d - 1]
            for col in range(ELT_FIELDS):
                row[col] = buf[col, k]
            row[E_HEIGHT] = _numpy_sum(hs, lo, hi) / (hi - lo)
            closed = 0.0
            silent = 1.0
            for c in range(clo, chi):
                if buf[E_CLOSURE, c] != 0.0:
                    closed = 1.0
                if buf[E_SILENCE, c] == 0.0:
                    silent = 0.0
            row[E_CLOSURE] = closed
            row[E_SILENCE] = silent
            if d == 0:
                for b in range(nb):
                    out_bands[q, b] = band_buf[k, b]
            else:
                for b in range(nb):
                    sub_bands[q, d - 1, b] = band_buf[k, b]
    next_out += n_out
    # drop what no later output frame reads: before floor(rate · next_out / fps) − P − reach
    drop = max(0, rate * next_out // fps - phases - reach) - base
    if drop > 0:
        drop = min(drop, held)
        for c in range(held - drop):
            for col in range(ELT_FIELDS):
                buf[col, c] = buf[col, c + drop]
            for b in range(nb):
                band_buf[c, b] = band_buf[c + drop, b]
        held -= drop
        base += drop
    state[ES_HELD], state[ES_BASE], state[ES_NEXT_OUT] = held, base, next_out
    return out, out_bands, sub, sub_bands


#: Slots of ``cue_z``'s constants: the memory (frames).
Z_MEMORY = 0
Z_CONSTS = 1


@_jit
def cue_z(
    raw: FloatArray,
    speech: npt.NDArray[np.bool_],
    mean: FloatArray,
    var: FloatArray,
    count: FloatArray,
    floor: FloatArray,
    consts: FloatArray,
) -> FloatArray:
    """``visemes.CueNorm``: each frame's cues as z-scores of the stream's running speech
    statistics, for ``n`` frames in order.

    ``raw`` (n, d) cue vectors; ``speech`` (n,) whether a frame updates the statistics
    (first, then the frame is scored with them).  The running ``mean`` and ``var`` (d,) and
    ``count`` (1,: the frames they are worth, capped at ``consts[Z_MEMORY]``) are updated
    in place.  Returns (n, d): ``(raw - mean) / sqrt(max(var, floor))``, ``floor`` (d,) > 0.
    """
    n, d = raw.shape
    # numba does not check bounds: the shapes are checked here, once.
    if (
        speech.shape[0] != n
        or mean.shape[0] != d
        or var.shape[0] != d
        or floor.shape[0] != d
        or count.shape[0] < 1
        or consts.shape[0] < Z_CONSTS
    ):
        raise ValueError("cue_z: inconsistent shapes")
    out = np.empty((n, d))
    memory = consts[Z_MEMORY]
    for i in range(n):
        if speech[i]:
            c = min(count[0] + 1.0, memory)
            count[0] = c
            w = 1.0 / c
            for k in range(d):
                dk = raw[i, k] - mean[k]
                mean[k] += w * dk
                var[k] += w * (dk * dk - var[k])
        for k in range(d):
            out[i, k] = (raw[i, k] - mean[k]) / math.sqrt(max(var[k], floor[k]))
    return out


@_jit
def viseme_inputs(
    cues: FloatArray,
    first: int,
    ts: npt.NDArray[np.int64],
    offsets: npt.NDArray[np.int64],
    reach: int,
    keys: npt.NDArray[np.int64],
    lips: FloatArray,
) -> FloatArray:
    """``visemes.model_input``: for each decided frame t of ``ts`` the cue rows of frames
    ``t + o`` (``o`` in ``offsets``; clamped to ``first`` and to ``min(t + reach, last)``,
    ``cues`` holding frames ``first .. last``), then the key one-hot (clipped to 0..2) and
    the lip height (NaN: 0).  Returns (n, len(offsets) · d + 4)."""
    m, d = cues.shape
    n, k = ts.shape[0], offsets.shape[0]
    if keys.shape[0] != n or lips.shape[0] != n or m == 0 or reach < 0:
        raise ValueError("viseme_inputs: inconsistent shapes")
    last = first + m - 1
    out = np.zeros((n, k * d + 4))
    for i in range(n):
        t = ts[i]
        hi = min(t + reach, last)
        for j in range(k):
            r = min(max(t + offsets[j], first), hi) - first
            if r < 0 or r >= m:
                raise ValueError("viseme_inputs: frame not held")
            for c in range(d):
                out[i, j * d + c] = cues[r, c]
        out[i, k * d + min(2, max(0, keys[i]))] = 1.0
        lip = lips[i]
        out[i, k * d + 3] = lip if math.isfinite(lip) else 0.0
    return out


@_jit
def viseme_rules(
    scores: FloatArray,
    closure: npt.NDArray[np.bool_],
    silence: npt.NDArray[np.bool_],
    keys: npt.NDArray[np.int64],
    is_open: npt.NDArray[np.bool_],
    closed: int,
    silent: int,
    closure_rule: bool,
    silence_rule: bool,
    open_rule: bool,
) -> npt.NDArray[np.int64]:
    """``visemes.apply_key_rules_many``: the class index of each frame from its scores
    (n, C): the first best class; a key-0 frame flagged by a rule → ``closed`` or
    ``silent``, whichever scores higher (``closed`` on a tie); with ``open_rule`` a key-2
    frame whose best class is not open (``is_open`` (C,)) → the first best open class."""
    n, nc = scores.shape
    if (
        closure.shape[0] != n
        or silence.shape[0] != n
        or keys.shape[0] != n
        or is_open.shape[0] != nc
    ):
        raise ValueError("viseme_rules: inconsistent shapes")
    out = np.empty(n, np.int64)
    for i in range(n):
        best = 0
        for c in range(1, nc):
            if scores[i, c] > scores[i, best]:
                best = c
        flagged = silence[i] or (closure[i] and closure_rule)
        if keys[i] == 0 and flagged and (closure_rule or silence_rule):
            best = closed if scores[i, closed] >= scores[i, silent] else silent
        elif open_rule and keys[i] == 2 and not is_open[best]:
            bo = -1
            for c in range(nc):
                if is_open[c] and (bo < 0 or scores[i, c] > scores[i, bo]):
                    bo = c
            best = bo
        out[i] = best
    return out


@_jit
def viseme_cues_z(
    held: FloatArray,
    fields: FloatArray,
    bands: FloatArray,
    norm: FloatArray,
    norm_bands: FloatArray,
    consts: FloatArray,
    normalise: bool,
    mean: FloatArray,
    var: FloatArray,
    count: FloatArray,
    floor: FloatArray,
    z_consts: FloatArray,
) -> FloatArray:
    """``viseme_cues`` of ``n`` frames, then (``normalise``) ``cue_z`` of them with the
    frames not flagged silent as speech, appended to the cue rows ``held`` (m, d): the
    (m + n, d) rows of ``visemes.VisemeStage``, all its state updated as the two kernels
    update it."""
    m, d = held.shape
    raw = viseme_cues(fields, bands, norm, norm_bands, consts, d)
    if normalise:
        raw = cue_z(raw, fields[:, V_SILENCE] == 0.0, mean, var, count, floor, z_consts)
    out = np.empty((m + raw.shape[0], d))
    out[:m] = held
    out[m:] = raw
    return out


#: Columns of the per-frame integers of :func:`viseme_z` and :func:`viseme_labels`.
M_INDEX, M_KEY, M_CLOSURE, M_SILENCE = range(4)
VISEME_META = 4


@_jit_numpy_errors
def viseme_z(
    cues: FloatArray,
    first: int,
    meta: npt.NDArray[np.int64],
    lips: FloatArray,
    offsets: npt.NDArray[np.int64],
    reach: int,
    mean: FloatArray,
    scale: FloatArray,
) -> FloatArray:
    """``(viseme_inputs(...) - mean) / scale``, elementwise as numpy computes it: the
    standardised model inputs of ``visemes.VisemeModel.logits``, for the decided frames
    whose index and key are the ``M_INDEX`` and ``M_KEY`` columns of ``meta``
    (n, VISEME_META) and whose lip heights are ``lips`` (n,).  Returns (n, d)."""
    if meta.shape[1] < VISEME_META:
        raise ValueError("viseme_z: inconsistent shapes")
    x = viseme_inputs(cues, first, meta[:, M_INDEX], offsets, reach, meta[:, M_KEY], lips)
    n, d = x.shape
    if mean.shape[0] != d or scale.shape[0] != d:
        raise ValueError("viseme_z: inconsistent shapes")
    for i in range(n):
        for j in range(d):
            x[i, j] = (x[i, j] - mean[j]) / scale[j]
    return x


@_jit
def viseme_labels(
    out: FloatArray,
    log_prior: FloatArray,
    meta: npt.NDArray[np.int64],
    raw_form: FloatArray,
    rules: npt.NDArray[np.void],
) -> tuple[npt.NDArray[np.int64], FloatArray]:
    """``visemes.VisemeStage.label_form_many`` after the model's matrix products: the
    class index and the mouth form of each frame.

    ``out`` (n, C): the model's scores before its prior (``VisemeModel.combine``);
    ``raw_form`` (n,): its form head before the bias, the gain and the clip
    (``VisemeModel.combine_with_raw_form``; NaN without a head); the key, closure and
    silence of each frame are columns of ``meta``; ``rules``: one record of
    ``visemes.RULES`` (the form head's bias, gain and decimals, the geometry's classes
    and the key rules).  Per frame, as numpy computes it there: the form ``clip((raw +
    bias) · gain, −1, 1)`` rounded as ``np.round`` rounds (``rint(f · 10^d) / 10^d``);
    the scores plus the geometry's offsets (``visemes.geometry_mask``: ``ruled_out`` on
    a rounded class where the form is at least ``form_side``, on a spread class where it
    is at most ``−form_side``, on ``closed`` and ``silent`` with key 1 or 2), plus the
    prior, written into ``out``; then :func:`viseme_rules`.
    """
    n, nc = out.shape
    r = rules[0]
    if (
        log_prior.shape[0] != nc
        or meta.shape[0] != n
        or meta.shape[1] < VISEME_META
        or raw_form.shape[0] != n
        or r.is_open.shape[0] != nc
    ):
        raise ValueError("viseme_labels: inconsistent shapes")
    form = np.empty(n)
    for i in range(n):
        f = raw_form[i]
        if r.has_form:
            f = (f + r.form_bias) * r.form_gain
            f = -1.0 if f < -1.0 else (1.0 if f > 1.0 else f)  # (NaN stays NaN)
        f = np.rint(f * r.form_scale) / r.form_scale
        form[i] = f
        shut = meta[i, M_KEY] != 0
        for c in range(nc):
            ruled = (
                (f >= r.form_side and r.rounded[c] != 0)
                or (f <= -r.form_side and r.spread[c] != 0)
                or (shut and r.closed_only[c] != 0)
            )
            out[i, c] = (out[i, c] + (r.ruled_out if ruled else 0.0)) + log_prior[c]
    is_open = np.empty(nc, np.bool_)
    for c in range(nc):
        is_open[c] = r.is_open[c] != 0
    best = viseme_rules(
        out,
        meta[:, M_CLOSURE] != 0,
        meta[:, M_SILENCE] != 0,
        meta[:, M_KEY],
        is_open,
        r.closed,
        r.silent,
        r.closure_rule != 0,
        r.silence_rule != 0,
        r.open_rule != 0,
    )
    return best, form


# ------------------------------------------------------------ key images by level
#: Slots of ``level_keys``'s state: the running range (lo, hi), the previous output
#: (0 before the first), whether the previous frame was a closing dip (0/1) and whether
#: the current run of likely closed lips (D11) has closed a frame yet (0/1); then the same
#: for each sub-frame phase (``LS_LABIAL_SUB + d - 1``, d = 1 .. MAX_SUBFRAMES).
LS_LO, LS_HI, LS_PREV, LS_PREV_DIP, LS_LABIAL_RUN, LS_LABIAL_SUB = range(6)
MAX_SUBFRAMES = 3
LEVEL_STATE = LS_LABIAL_SUB + MAX_SUBFRAMES
#: Slots of its constants (streaming.py's D10 constants and the Params).
(
    LC_OPEN_LEVEL,
    LC_ABS_FLOOR_DB,
    LC_CLOSE_REL,
    LC_DIP_SPREAD,
    LC_PAUSE_REL,
    LC_PAUSE_OVER_FLOOR,
    LC_OPEN_HYST,
    LC_LABIAL_ON,
    LC_LABIAL_REOPEN,
    LC_LABIAL_LOW_MIN,
) = range(10)
LEVEL_CONSTS = 10


#: :func:`level_keys`' ``lookahead`` for the ``offline`` filter (``params.OFFLINE``, which
#: the compiled code cannot take): no frame is decided before ``final``. The kernels'
#: only negative look-ahead; any other is a number of frames.
LOOKAHEAD_OFFLINE = -1


@_jit
def level_keys(
    fields: FloatArray,
    first: int,
    n_before: int,
    next_t: int,
    lookahead: int,
    final: bool,
    state: FloatArray,
    consts: FloatArray,
    labial: FloatArray,
    sub: FloatArray,
    sub_p: FloatArray,
    sub_at: int,
) -> tuple[npt.NDArray[np.int64], FloatArray]:
    """``streaming.LimitedFilter``'s ``keys="levels"`` rule (D10, with D11) over one push.

    ``fields`` (h, ELT_FIELDS): the ELT frames ``first .. first + h - 1`` (E_* columns,
    as ``elt_push`` gives them), of which ``n_before ..`` arrive now, one after another;
    they must include frame ``next_t - 2`` (or 0) onwards.  As each arrives it widens the
    running range (if its height is finite and its power above the absolute floor), then
    every frame ``t`` with ``t + lookahead`` arrived is decided (:data:`LOOKAHEAD_OFFLINE`:
    none until ``final``, which decides the rest).  ``state`` (LEVEL_STATE,) is updated in place.
    ``labial`` (h,): each frame's probability of closed lips (``labial.CompiledLabialStage``; NaN:
    none), known for every frame decided.  ``sub`` (h, P, ELT_FIELDS): the frames'
    sub-frames (``elt_push``), each phase a run rule of its own (P = 0: none); ``sub_p``
    (P, rows): their probabilities, frame ``k`` in column ``sub_at + k - first`` (one row a
    phase, so that each is a contiguous buffer for ``labial_push``).
    Returns the key image (0, 1, 2) and the lip height (0..1) of each frame decided,
    from ``next_t`` on.
    """
    h = fields.shape[0]
    n_total = first + h
    phases = sub.shape[1]
    # numba does not check bounds: the shapes are checked here, once.
    if (
        fields.shape[1] < ELT_FIELDS
        or labial.shape[0] != h
        or sub.shape[0] != h
        or sub.shape[2] < ELT_FIELDS
        or sub_p.shape[0] != phases
        or sub_at < 0
        or sub_at + h > sub_p.shape[1]
        or phases > MAX_SUBFRAMES
        or state.shape[0] < LEVEL_STATE
        or consts.shape[0] < LEVEL_CONSTS
        or first < 0
        or n_before < first
        or n_before > n_total
        or next_t > n_before
        or max(0, next_t - 2) < first
        or lookahead < LOOKAHEAD_OFFLINE
    ):
        raise ValueError("level_keys: inconsistent shapes or indices")
    open_level = consts[LC_OPEN_LEVEL]
    hyst = consts[LC_OPEN_HYST]
    abs_floor = consts[LC_ABS_FLOOR_DB]
    m_max = n_total - next_t
    keys = np.empty(m_max, np.int64)
    lips = np.empty(m_max)
    m = 0
    t = next_t
    a = n_before
    flushed = False
    while True:
        if a < n_total:  # frame a arrives
            fa = fields[a - first]
            if math.isfinite(fa[E_HEIGHT]) and fa[E_POWER_DB] >= abs_floor:
                state[LS_LO] = min(state[LS_LO], fa[E_HEIGHT])
                state[LS_HI] = max(state[LS_HI], fa[E_HEIGHT])
            a += 1
            n = a
            if lookahead == LOOKAHEAD_OFFLINE:
                continue
            last = n - 1 - lookahead  # decide t ≤ last
        elif final and not flushed:
            flushed = True
            n = n_total
            last = n - 1
        else:
            break
        lo, hi = state[LS_LO], state[LS_HI]
        span = max(hi - lo, 1e-9)
        while t <= last:
            f = fields[t - first]
            pdb = f[E_POWER_DB]
            rel = pdb - f[E_LEVEL_DB]
            closure = f[E_CLOSURE] != 0.0
            db1 = fields[max(t - 1, 0) - first, E_POWER_DB]
            db2 = fields[max(t - 2, 0) - first, E_POWER_DB]
            nxt = t if lookahead == 0 else min(t + 1, n - 1)
            dbn = fields[nxt - first, E_POWER_DB]
            low = db1  # min(db1, db2, dbn) as Python takes it (a NaN first stays)
            if db2 < low:
                low = db2
            if dbn < low:
                low = dbn
            dip = closure and pdb <= low
            closed = (
                dip
                or (closure and rel <= consts[LC_CLOSE_REL])
                or (closure and state[LS_PREV_DIP] != 0.0 and pdb - db1 <= consts[LC_DIP_SPREAD])
            )
            state[LS_PREV_DIP] = 1.0 if dip else 0.0
            # D11: a closure the lips do not make stays open; in a run of likely closed
            # lips, the first frame whose energy is mostly low and whose height is below
            # the open level closes, once a run (NaN compares false: no probability or no
            # height, no change; a NaN probability ends the run)
            p_here = labial[t - first]
            if closed and p_here < consts[LC_LABIAL_REOPEN]:
                closed = False
            if not p_here >= consts[LC_LABIAL_ON]:
                state[LS_LABIAL_RUN] = 0.0
            elif (
                state[LS_LABIAL_RUN] == 0.0
                and f[E_SILENCE] == 0.0
                and f[E_LOW_RATIO] >= consts[LC_LABIAL_LOW_MIN]
                and (f[E_HEIGHT] - lo) / span < open_level
            ):
                closed = True
                state[LS_LABIAL_RUN] = 1.0
            # the same rule on each sub-frame (the frame read 10, 20, 30 ms earlier: a
            # murmur shorter than a frame's period falls between two frames), this frame's
            # height below the open level too
            for d in range(phases):
                slot = LS_LABIAL_SUB + d
                sf = sub[t - first, d]
                if not sub_p[d, sub_at + t - first] >= consts[LC_LABIAL_ON]:
                    state[slot] = 0.0
                elif (
                    state[slot] == 0.0
                    and sf[E_SILENCE] == 0.0
                    and sf[E_LOW_RATIO] >= consts[LC_LABIAL_LOW_MIN]
                    and (sf[E_HEIGHT] - lo) / span < open_level
                    and (f[E_HEIGHT] - lo) / span < open_level
                ):
                    closed = True
                    state[slot] = 1.0
            below = not pdb >= abs_floor  # (NaN: below)
            pause = (
                f[E_SILENCE] != 0.0
                or f[E_PERIOD] == 2.0
                or rel <= consts[LC_PAUSE_REL]
                or pdb - f[E_FLOOR_DB] <= consts[LC_PAUSE_OVER_FLOOR]
                or below
            )
            v = 0
            if not (pause or closed):
                # open from open_level + hyst, open until it falls below open_level - hyst
                prev = int(state[LS_PREV])
                thr = open_level - hyst if prev == 2 else open_level + hyst
                v = 2 if (f[E_HEIGHT] - lo) / span >= thr else 1
                if lookahead != 0 and (prev == 1 or prev == 2) and v != prev and t + 1 < n:
                    hn = fields[t + 1 - first, E_HEIGHT]
                    thr_n = open_level - hyst if v == 2 else open_level + hyst
                    v_next = 2 if (hn - lo) / span >= thr_n else 1
                    if v_next != v:
                        v = prev
            state[LS_PREV] = v
            keys[m] = v
            lip = (f[E_HEIGHT] - lo) / span  # clipped to 0..1 as min(1, max(0, .)) does
            lips[m] = 0.0 if below or not lip > 0.0 else (lip if lip < 1.0 else 1.0)
            m += 1
            t += 1
    return keys[:m], lips[:m]


# ------------------------------------------------------------ the standard sets
#: Veltkamp's splitting constant for float64 (2^27 + 1): a double splits into two halves
#: of 26 bits whose products are exact.
_SPLIT = 134217729.0


@_jit
def py_round(v: float, scale: float, margin: float) -> float:
    """``round(v, d)`` as Python rounds it (``scale`` = 10^d, exact): the double nearest
    to ``v · 10^d`` rounded half to even, exactly, divided by ``10^d``.

    ``rint(v · scale)`` is that integer unless ``v · scale`` falls within ``margin``
    (≫ its rounding error) of a half; there the exact product ``v · scale = p + e`` (Dekker's
    two-product, no fused multiply-add) tells on which side of the half ``v · 10^d`` lies,
    or that it is on it.  The division of two exact values is correctly rounded, as
    Python's conversion of the rounded decimal back to a double."""
    p = v * scale
    n = np.rint(p)
    below = math.floor(p)
    if abs(p - below - 0.5) < margin:
        t = _SPLIT * v
        vh = t - (t - v)
        vl = v - vh
        t = _SPLIT * scale
        sh = t - (t - scale)
        sl = scale - sh
        e = ((vh * sh - p) + vh * sl + vl * sh) + vl * sl
        d = (p - (below + 0.5)) + e  # (p − half: exact; the sign of d is the exact one)
        if d > 0.0:
            n = below + 1.0
        elif d < 0.0:
            n = below
        else:  # on the half: to even
            n = below if below % 2.0 == 0.0 else below + 1.0
        n = math.copysign(n, p)  # (−0.5 < p < 0 rounds to −0.0, as rint)
    return float(n / scale)


@_jit
def set_weights(frames: FloatArray, tables: npt.NDArray[np.void]) -> tuple[FloatArray, FloatArray]:
    """The Oculus and ARKit weights of ``n`` frames (``sets.frame_fields_many``), each
    float by the operations of ``sets._oculus`` and ``sets._arkit``, in their order, on
    the whole rows of the tables (a column that is 0 in both profiles gives 0.0, as the
    sparse forms leave it).

    ``frames`` (n, 4): the table row (``sets.ROWS`` index), key image, lip height
    (clipped) and form (checked) of each frame; ``tables``: one
    record of ``sets.kernel_tables()``.  Returns the Oculus weights (n, 15) and the ARKit
    weights (n, names), each rounded as Python's ``round`` (:func:`py_round`).
    """
    t = tables[0]
    n = frames.shape[0]
    n_rows, n_cons = t.oculus_low.shape
    n_anchor, n_vowel = t.vowel_low.shape
    n_names = t.arkit_side.shape[0]
    if (
        frames.shape[1] != 4
        or t.arkit_base.shape[0] != n_rows
        or t.arkit_base.shape[1] != n_names
        or t.vowel_span.shape[0] != n_anchor - 1
        or n_anchor < 2
    ):
        raise ValueError("set_weights: inconsistent shapes")
    for i in range(n):
        if not (0 <= frames[i, 0] < n_rows and 0 <= frames[i, 1] < t.key_open.shape[0]):
            raise ValueError("set_weights: a row or key outside the tables")
    scale, margin = t.scale, t.half_margin
    oc = np.empty((n, n_cons + n_vowel))
    ar = np.empty((n, n_names))
    for i in range(n):
        row, f = int(frames[i, 0]), frames[i, 3]
        o = t.key_open[int(frames[i, 1])] + t.lip_open * frames[i, 2]
        c = 1.0 - o
        # Oculus: sil and the consonants, then the vowel mass shared at form f
        for j in range(n_cons):
            v = c * t.oculus_low[row, j] + o * t.oculus_high[row, j]
            oc[i, j] = py_round(v, scale, margin)
        mass = c * t.mass_low[row] + o * t.mass_high[row]
        a = 0
        for k in range(n_anchor):  # bisect_right
            if t.vowel_forms[k] <= f:
                a += 1
        a = min(max(a - 1, 0), n_anchor - 2)
        x = (f - t.vowel_forms[a]) / t.vowel_span[a]
        u = 1.0 - x
        for k in range(n_vowel):
            here = c * t.vowel_low[a, k] + o * t.vowel_high[a, k]
            if x == 0.0:
                share = here
            else:
                share = u * here + x * (c * t.vowel_low[a + 1, k] + o * t.vowel_high[a + 1, k])
            oc[i, n_cons + k] = py_round(mass * share, scale, margin)
        # the rounding residue onto the (first) largest weight
        best = 0
        total = 0.0
        for j in range(n_cons + n_vowel):
            if oc[i, j] > oc[i, best]:
                best = j
            total += oc[i, j]
        oc[i, best] = py_round(oc[i, best] + (1.0 - total), scale, margin)
        # ARKit: the class's shapes at this openness, mouthClose ≤ jawOpen, the width
        for j in range(n_names):
            v = 0.0
            if t.arkit_side[j] == 0:
                v = t.arkit_base[row, j] + t.arkit_gain[row, j] * o
                v = 0.0 if v <= 0.0 else (1.0 if v > 1.0 else v)
            ar[i, j] = v
        if t.close >= 0:
            close, jaw = t.close, t.jaw
            ar[i, close] = ar[i, jaw] if ar[i, jaw] < ar[i, close] else ar[i, close]
        for j in range(n_names):
            side = t.arkit_side[j]
            if side == 0:
                ar[i, j] = py_round(ar[i, j], scale, margin)
            elif (side < 0 and f < 0.0) or (side > 0 and f > 0.0):
                ramp = ((-f if f < 0.0 else f) - t.arkit_start[j]) / t.arkit_span[j]
                if ramp > 0.0:
                    v = ramp * (t.arkit_wbase[j] + t.arkit_wgain[j] * o)
                    v = 0.0 if v <= 0.0 else (1.0 if v > 1.0 else v)
                    ar[i, j] = py_round(v, scale, margin)
    return oc, ar


# ------------------------------------------------------------ D11: lip closure heard
#: Cues of a D11 row before the band shape (``labial.SCALARS``: the two balances, the
#: relative power, the low ratio, voicing, log F1); then the shape, the energy above
#: 1 kHz and the power (dB).
LABIAL_SCALARS = 6


@_jit
def labial_push(
    fields: FloatArray,
    bands: FloatArray,
    final: bool,
    state: npt.NDArray[np.void],
    model: npt.NDArray[np.void],
    dest: FloatArray,
    dest_first: int,
) -> FloatArray:
    """``labial.LabialStage``'s ``push`` then ``probabilities(last frame, final)``,
    compiled, frame by frame in the same floating-point operations (the plain-Python
    stage is the specification: ``tests/core/test_labial.py`` checks the two give the
    same bits, for any chunking).

    ``fields`` (n, ELT_FIELDS) and ``bands`` (n, B) float64: the next ``n`` ELT frames
    (B < the model's bands: no bands, no probability).  ``state``: one record of
    ``labial.STATE``, updated in place: the stage's ``reach`` and the running mean's
    ``memory``; ``pushed`` (frames so far), ``next`` (the next frame whose probability is
    due), ``count`` and ``mean`` (the running mean of the cues); ``cues`` the normalised
    cues of the last frames (frame ``k`` at row ``k % len``: as far back as the stacking
    reaches) with ``banded``, whether each had bands, and ``levels`` the energy above
    1 kHz and the power (dB) of the last frames (as far back as the drops look).
    ``model``: one record of ``labial.MODEL``: ``weights`` (N_FEATURES,) and ``bias``
    with the standardisation folded in, ``offsets``, ``history``, ``ranges`` (4, 2) the
    band runs of the balances and the clamps of the cues.

    Returns the probabilities of frames ``next ..`` whose ``t + reach`` has arrived
    (``final``: of every frame pushed), NaN for a frame without bands; also writes the
    probability of frame ``k`` to ``dest[k - dest_first]`` (NaN for a frame pushed whose
    probability is not known yet), unless ``dest`` is empty.

    Python's ``max(a, b)`` is ``b if b > a else a`` and ``min(a, b)`` ``b if b < a else
    a``: written so here, for the same result on NaN and signed zeros; sums add left to
    right as ``sum()`` does (before Python 3.12, whose ``sum`` of floats compensates);
    ``10.0 ** v``, ``log10``, ``log`` and ``exp`` are the C library's, as Python's are.
    """
    s = state[0]
    m = model[0]
    n = fields.shape[0]
    n_norm = s.mean.shape[0]
    cue_ring = s.cues.shape[0]
    level_ring = s.levels.shape[0]
    nb = n_norm - LABIAL_SCALARS
    reach = s.reach
    history = m.history
    n_off = m.offsets.shape[0]
    first_off = m.offsets[0]
    write = dest.shape[0] > 0
    # numba does not check bounds: the shapes are checked here, once.
    if (
        fields.shape[1] < ELT_FIELDS
        or bands.shape[0] != n
        or s.cues.shape[1] != n_norm
        or s.banded.shape[0] != cue_ring
        or s.levels.shape[1] != 2
        or reach < 0
        or history < 1
        or m.weights.shape[0] != n_off * n_norm + 2
        or cue_ring < reach - first_off + 1
        or level_ring < history + reach + 1
        or (write and (dest_first > s.next or s.pushed + n - dest_first > dest.shape[0]))
    ):
        raise ValueError("labial_push: inconsistent shapes")
    for r in range(n_off):
        if m.offsets[r] < first_off:
            raise ValueError("labial_push: offsets not in increasing order")
    for r in range(4):
        if not 0 <= m.ranges[r, 0] < m.ranges[r, 1] <= nb:
            raise ValueError("labial_push: a band run outside the bands")
    out = np.empty(n + reach + 1)
    k = 0
    power = np.empty(nb)
    sums = np.empty(4)
    for j in range(n + 1):
        if j < n:
            slot, level = s.pushed % cue_ring, s.pushed % level_ring
            if write:
                dest[s.pushed - dest_first] = math.nan
            if bands.shape[1] < nb:  # a frame without bands: no cues (zeros to its neighbours)
                s.banded[slot] = 0
                for c in range(n_norm):
                    s.cues[slot, c] = 0.0
                s.levels[level, 0] = 0.0
                s.levels[level, 1] = 0.0
            else:
                s.banded[slot] = 1
                # the cue row (labial.frame_row)
                for c in range(nb):
                    power[c] = 10.0 ** bands[j, c]
                for r in range(4):
                    acc = 0.0
                    for c in range(m.ranges[r, 0], m.ranges[r, 1]):
                        acc += power[c]
                    sums[r] = 10.0 * math.log10(acc) if acc > 0.0 else -math.inf
                pdb = fields[j, E_POWER_DB]
                rel = pdb - fields[j, E_LEVEL_DB]
                if math.isnan(rel):
                    rel = 0.0
                else:
                    rel = rel if rel > m.rel_min_db else m.rel_min_db
                    rel = rel if rel < 0.0 else 0.0
                f1 = fields[j, E_F1]
                f1 = m.f1_missing if math.isnan(f1) else f1
                f1 = f1 if f1 > m.f1_min else m.f1_min
                f1 = f1 if f1 < m.f1_max else m.f1_max
                lr = fields[j, E_LOW_RATIO]
                vo = fields[j, E_VOICING]
                top = bands[j, 0]
                for c in range(1, nb):
                    if bands[j, c] > top:
                        top = bands[j, c]
                s.cues[slot, 0] = sums[0] - sums[1]
                s.cues[slot, 1] = sums[2] - sums[3]
                s.cues[slot, 2] = rel
                s.cues[slot, 3] = lr if math.isfinite(lr) else 0.0
                s.cues[slot, 4] = vo if math.isfinite(vo) else 0.0
                s.cues[slot, 5] = math.log(f1)
                for c in range(nb):
                    v = bands[j, c] - top
                    v = v if v > m.shape_min else m.shape_min
                    s.cues[slot, LABIAL_SCALARS + c] = v if v < 0.0 else 0.0
                s.levels[level, 0] = sums[1]
                s.levels[level, 1] = pdb
                # relative to the running mean (labial.normalise), which a speech frame moves
                finite = True
                for c in range(n_norm):
                    if not math.isfinite(s.cues[slot, c] - s.mean[c]):
                        finite = False
                if finite and fields[j, E_SILENCE] == 0.0:
                    count = s.count + 1.0
                    s.count = s.memory if s.memory < count else count
                    w = 1.0 / s.count
                    for c in range(n_norm):
                        x = s.cues[slot, c]
                        mu = s.mean[c]
                        s.cues[slot, c] = x - mu
                        s.mean[c] = mu + (x - mu) * w
                else:
                    for c in range(n_norm):
                        d = s.cues[slot, c] - s.mean[c]
                        s.cues[slot, c] = d if math.isfinite(d) else 0.0
            s.pushed += 1
        elif not final:
            break
        last = s.pushed - 1
        # every frame whose t + reach has arrived (at the end: every frame)
        while s.next <= last - (reach if j < n else 0):
            t = s.next
            s.next += 1
            p = math.nan
            if s.banded[t % cue_ring] != 0:
                # the logistic of the stacked features (labial.frame_features), term by term
                acc = 0.0
                pos = 0
                for oi in range(n_off):
                    o = m.offsets[oi]
                    o = reach if reach < o else o
                    i = t + o
                    i = 0 if i < 0 else (last if i > last else i)
                    for c in range(n_norm):
                        acc += s.cues[i % cue_ring, c] * m.weights[pos]
                        pos += 1
                for col in range(2):  # the drops of the energy above 1 kHz and the power
                    i = t - 1 if t - 1 > 0 else 0
                    top = s.levels[i % level_ring, col]
                    for back in range(2, history + 1):
                        i = t - back if t - back > 0 else 0
                        v = s.levels[i % level_ring, col]
                        if v > top:
                            top = v
                    d = top - s.levels[t % level_ring, col]
                    acc += (d if math.isfinite(d) else 0.0) * m.weights[pos]
                    pos += 1
                logit = acc + m.bias
                logit = logit if logit > -50.0 else -50.0
                logit = logit if logit < 50.0 else 50.0
                p = 1.0 / (1.0 + math.exp(-logit))
            out[k] = p
            k += 1
            if write:
                dest[t - dest_first] = p
    return out[:k]


@_jit
def level_keys_labial(
    fields: FloatArray,
    first: int,
    n_before: int,
    next_t: int,
    lookahead: int,
    final: bool,
    state: FloatArray,
    consts: FloatArray,
    labial: FloatArray,
    bands: FloatArray,
    labial_state: npt.NDArray[np.void],
    labial_model: npt.NDArray[np.void],
    sub: FloatArray,
    sub_p: FloatArray,
    sub_at: int,
    sub_new: FloatArray,
    sub_bands: FloatArray,
) -> tuple[npt.NDArray[np.int64], FloatArray]:
    """:func:`level_keys` with D11's stage first, in one call: :func:`labial_push` of the
    frames arriving (``n_before ..``: their rows of ``fields`` and their ``bands``) with
    ``labial_state[0]`` and ``labial_model``, which writes the probabilities into
    ``labial`` (frame ``k`` at ``k - first``), the same for each sub-frame phase ``d``
    (``sub_new`` (P, n arriving, ELT_FIELDS) and ``sub_bands`` (P, n, B): the arriving
    frames' sub-frames, ``labial_state[d]``, into row ``d`` of ``sub_p``), then the level
    rule reading them.  (Each phase's call takes arrays of the layouts the frames' call
    takes, so ``labial_push`` compiles once.)"""
    phases = sub.shape[1]
    new = n_before - first
    if (
        labial_state.shape[0] < phases + 1
        or sub_new.shape[0] != phases
        or sub_bands.shape[0] != phases
        or sub_p.shape[0] != phases
        or sub_new.shape[1] != fields.shape[0] - new
    ):
        raise ValueError("level_keys_labial: a sub-frame phase without its state or rows")
    labial_push(fields[new:], bands, final, labial_state[0:1], labial_model, labial, first)
    for d in range(phases):
        labial_push(
            sub_new[d][0:],
            sub_bands[d],
            final,
            labial_state[d + 1 : d + 2],
            labial_model,
            sub_p[d],
            first - sub_at,
        )
    return level_keys(
        fields, first, n_before, next_t, lookahead, final, state, consts, labial, sub, sub_p,
        sub_at,
    )  # fmt: skip
