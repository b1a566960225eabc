"""Compiled per-row loops of the analysis (numba), where numpy pays per call, not per row.

``lpc_formants`` replaces, per analysis frame, the Levinson recursion and the
companion-matrix eigenvalues (``formants.levinson`` + ``formants.formants_from_lpc``,
kept as the reference implementation and the fallback): the LPC roots come from the
Aberth–Ehrlich iteration, which finds all roots of the degree-``p`` polynomial at once
and converges in about 7 sweeps for LPC polynomials.  On the natural corpus it gives the
same F1/F2 as the eigenvalues to 1e-11 Hz (``tests/core/test_kernels.py``).  A row whose
iteration has not converged in :data:`MAX_SWEEPS` sweeps is flagged, and the caller
takes the eigenvalue path for it.

The functions are compiled on first use (≈ 6 s for all of them) and cached on disk
(numba ``cache=True``: ``NUMBA_CACHE_DIR`` if set, else a writable ``__pycache__`` next to
this file, else ``~/.cache/numba``; loading the cache takes under a second).  Where none
is writable they are compiled in memory at each start (:data:`CACHED` is False).
:func:`warm_up` compiles them up front, so that a server does not stall its first session.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba
import numpy as np
import numpy.typing as npt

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


def _jit(f: F) -> F:
    global CACHED
    try:
        return cast(F, numba.njit(cache=True, nogil=True)(f))
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        CACHED = False
        return cast(F, numba.njit(nogil=True)(f))


@_jit
def _levinson_row(r: FloatArray, a: FloatArray) -> None:
    """One row of formants.levinson: ``r`` (p+1,) → ``a`` (p+1,), in place."""
    p = a.shape[0] - 1
    a[:] = 0.0
    a[0] = 1.0
    err = r[0]
    if not err > 0.0:
        return
    prev = np.empty(p + 1)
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


@_jit
def _aberth_row(a: FloatArray, z: npt.NDArray[np.complex128]) -> bool:
    """All roots of ``z^p + a[1] z^(p-1) + … + a[p]`` into ``z`` (p,); True if converged."""
    p = a.shape[0] - 1
    done = np.zeros(p, dtype=np.bool_)
    for k in range(p):
        # Start on a circle inside the unit circle (LPC roots are), off the real axis.
        z[k] = 0.9 * np.exp(1j * (2.0 * math.pi * (k + 0.25) / p + 0.4))
    for _ in range(MAX_SWEEPS):
        all_done = True
        for k in range(p):
            if done[k]:
                continue
            zk = z[k]
            pv = 1.0 + 0.0j
            dv = 0.0j
            for j in range(1, p + 1):
                dv = dv * zk + pv
                pv = pv * zk + a[j]
            if dv == 0.0:
                return False
            ratio = pv / dv
            # s = Σ 1 / (zk − zj), with 1/d = conj(d) / |d|² (numba's complex division
            # guards against overflow, which roots inside the unit circle cannot cause).
            sr = 0.0
            si = 0.0
            for j in range(p):
                if j != k:
                    dr = zk.real - z[j].real
                    di = zk.imag - z[j].imag
                    q = dr * dr + di * di
                    if q == 0.0:
                        return False
                    sr += dr / q
                    si -= di / q
            denom = 1.0 - ratio * complex(sr, si)
            if denom == 0.0:
                return False
            w = ratio / denom
            z[k] = zk - w
            if abs(w) < ROOT_TOL * max(1.0, abs(zk)):
                done[k] = True
            else:
                all_done = False
        if all_done:
            return True
    return False


@_jit
def lpc_formants(
    r: FloatArray, rate: float, min_hz: float, max_bw_hz: float
) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray]:
    """Levinson on autocorrelations ``r`` (m, p+1), then F1/F2 from the LPC roots.

    Returns ``a`` (m, p+1) as formants.levinson, ``f1``, ``f2`` (m,) in Hz as
    formants.formants_from_lpc (NaN where fewer than two resonances), and ``ok`` (m,):
    False where the root iteration did not converge (f1/f2 of those rows are NaN and
    must be recomputed by the caller).
    """
    m = r.shape[0]
    p = r.shape[1] - 1
    a = np.empty((m, p + 1))
    f1 = np.full(m, np.nan)
    f2 = np.full(m, np.nan)
    ok = np.ones(m, dtype=np.bool_)
    z = np.empty(p, dtype=np.complex128)
    nyq_lim = rate / 2.0 - 50.0
    for i in range(m):
        _levinson_row(r[i], a[i])
        if not r[i, 0] > 0.0:
            continue  # digital silence: A(z) = 1, no resonance (f1 = f2 = NaN)
        if p < 2:
            ok[i] = False
            continue
        if not _aberth_row(a[i], z):
            ok[i] = False
            continue
        lo1 = math.inf
        lo2 = math.inf
        for k in range(p):
            ang = math.atan2(z[k].imag, z[k].real)
            if not ang > 0.0:
                continue
            freq = ang * rate / (2.0 * math.pi)
            bw = -math.log(max(abs(z[k]), 1e-12)) * rate / math.pi
            if freq >= min_hz and freq <= nyq_lim and bw <= max_bw_hz:
                if freq < lo1:
                    lo2 = lo1
                    lo1 = freq
                elif freq < lo2:
                    lo2 = freq
        if math.isfinite(lo2):
            f1[i] = lo1
            f2[i] = lo2
    return a, f1, f2, ok


@_jit
def spectral_cues(
    raw: FloatArray,
    p0: FloatArray,
    ac: FloatArray,
    kept: int,
    lo: int,
    hi: int,
    band_lo: int,
    lag_lo: int,
    lag_hi: int,
    rate: float,
    scale: float,
    voicing_min: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Per row: power, band power, low/high ratios, f0 and voicing (formants.FrameFeatures).

    ``raw`` (m, win): the frames; ``p0`` (m, nfft/2+1): their power spectra; ``ac``
    (m, 2·kept): the LPC residual's autocorrelation.  Bin limits as in formants.py:
    ``lo`` (400 Hz), ``hi`` (3 kHz), ``band_lo`` (250 Hz), ``kept`` (the LPC cut-off);
    pitch lags ``lag_lo .. lag_hi`` (interior local maxima only); ``scale`` turns a bin
    sum into int16² mean-square units.
    """
    m, nbin = p0.shape
    win = raw.shape[1]
    if raw.shape[0] != m or ac.shape[0] != m or not (0 < lo <= kept < nbin):
        raise ValueError("spectral_cues: inconsistent shapes")  # numba does not check bounds
    if not (lag_lo >= 2 and lag_hi + 1 < ac.shape[1] and band_lo >= 0):
        raise ValueError("spectral_cues: lag or band range outside the arrays")
    power = np.empty(m)
    band_power = np.empty(m)
    low_ratio = np.empty(m)
    high_ratio = np.zeros(m)
    f0 = np.full(m, np.nan)
    voicing = np.zeros(m)
    for i in range(m):
        acc = 0.0
        for k in range(win):
            acc += raw[i, k] * raw[i, k]
        power[i] = acc / win * (32768.0 * 32768.0)
        low = 0.0
        for k in range(1, lo + 1):
            low += p0[i, k]
        cut = low
        for k in range(lo + 1, kept + 1):
            cut += p0[i, k]
        band = 0.0
        for k in range(band_lo, kept + 1):
            band += p0[i, k]
        total = cut
        for k in range(kept + 1, nbin):
            total += p0[i, k]
        low_ratio[i] = low / (cut + 1e-20)
        band_power[i] = band * scale
        if hi < nbin:
            high = 0.0
            for k in range(hi, nbin):
                high += p0[i, k]
            high_ratio[i] = high / (total + 1e-20)
        norm = max(ac[i, 0], 1e-20)
        best = -np.inf
        best_lag = 0
        for lag in range(lag_lo, lag_hi + 1):
            v = ac[i, lag] / norm
            if v > ac[i, lag - 1] / norm and v >= ac[i, lag + 1] / norm and v > best:
                best = v
                best_lag = lag
        v = max(best, 0.0)
        voicing[i] = v
        if v > voicing_min:
            f0[i] = rate / best_lag
    return power, band_power, low_ratio, high_ratio, f0, voicing


#: Slots of the tracker state vector (``track``'s ``state``).
(
    ST_LEVEL,
    ST_LOW_RUN,
    ST_LAST_VOWEL,
    ST_PREV,
    ST_VOTES_F,
    ST_VOTES_M,
    ST_N_RECENT,
    ST_N_HIST,
    ST_HIST_POS,
) = range(9)
TRACK_STATE = 9
#: Slots of ``track``'s ``consts``.
(
    C_LEVEL_DECAY,
    C_VOWEL_OVER_FLOOR,
    C_VOWEL_UNDER_LEVEL,
    C_SILENCE_OVER_FLOOR,
    C_SILENCE_UNDER_LEVEL,
    C_CLOSURE_DIP,
    C_CLOSURE_LOW_RATIO,
    C_CLOSURE_MAX_F1,
    C_FIXED_THRESHOLD,
    C_ALPHA,
    C_DECAY,
    C_GENDER_SPLIT,
    C_F1_LO,
    C_F1_HI,
    C_F2_LO,
    C_F2_HI,
    C_LOG_C1_MALE,
    C_LOG_C2_MALE,
    C_LOG_C1_FEMALE,
    C_LOG_C2_FEMALE,
    C_HEIGHT_SCALE,
    C_SIN,
    C_COS,
) = range(23)
TRACK_CONSTS = 23


@_jit
def track(
    band_power: FloatArray,
    power: FloatArray,
    low_ratio: FloatArray,
    f1: FloatArray,
    f2: FloatArray,
    f0: FloatArray,
    state: FloatArray,
    recent: FloatArray,
    hist: FloatArray,
    consts: FloatArray,
    flags: npt.NDArray[np.int64],
) -> tuple[
    FloatArray,
    npt.NDArray[np.bool_],
    npt.NDArray[np.bool_],
    npt.NDArray[np.int64],
    FloatArray,
    FloatArray,
]:
    """The causal §3.1 recursion of ``lipheight.LipHeightTracker`` over ``m`` frames.

    Inputs per frame (m,): band power and power (int16² mean square), low-band ratio,
    F1, F2, F0 (Hz, NaN if none).  State, updated in place: ``state`` (TRACK_STATE,),
    ``recent`` (the dB of recent vowel frames, oldest first, ``state[ST_N_RECENT]`` in
    use) and ``hist`` (a ring of the last ``len(hist)`` frames' dB for the noise floor,
    ``state[ST_N_HIST]`` filled, next write at ``state[ST_HIST_POS]``).  ``consts``: the
    C_* values (lipheight.py's constants and the Params); ``flags``: fixed power (0/1),
    closure detection (0/1), gender (0 auto, 1 male, 2 female), voiceless run (frames).

    Returns heights, closure flags, silence flags, periods (0 vowel, 1 consonant,
    2 voiceless), the speech level and the noise floor (dB), each (m,).
    """
    m = band_power.shape[0]
    if (
        power.shape[0] != m
        or low_ratio.shape[0] != m
        or f1.shape[0] != m
        or f2.shape[0] != m
        or f0.shape[0] != m
        or state.shape[0] < TRACK_STATE
        or consts.shape[0] < TRACK_CONSTS
        or flags.shape[0] < 4
        or hist.shape[0] < 1
        or recent.shape[0] < 1
    ):
        raise ValueError("track: inconsistent shapes")  # numba does not check bounds
    heights = np.empty(m)
    closure = np.zeros(m, dtype=np.bool_)
    silence = np.zeros(m, dtype=np.bool_)
    periods = np.empty(m, dtype=np.int64)
    levels = np.empty(m)
    floors = np.empty(m)
    fixed, closure_detect, gender, voiceless_run = flags[0], flags[1], flags[2], flags[3]
    cap = recent.shape[0]
    width = hist.shape[0]
    level = state[ST_LEVEL]
    low_run = int(state[ST_LOW_RUN])
    last_vowel = state[ST_LAST_VOWEL]
    prev = state[ST_PREV]
    votes_f = int(state[ST_VOTES_F])
    votes_m = int(state[ST_VOTES_M])
    n_recent = int(state[ST_N_RECENT])
    n_hist = int(state[ST_N_HIST])
    pos = int(state[ST_HIST_POS])
    for j in range(m):
        x = 10.0 * math.log10(band_power[j] + 1.0)
        hist[pos] = x
        pos = (pos + 1) % width
        n_hist = min(n_hist + 1, width)
        floor = hist[0]
        for k in range(1, n_hist):
            floor = min(floor, hist[k])
        floors[j] = floor
        level = max(x, level - consts[C_LEVEL_DECAY])
        levels[j] = level
        if fixed:
            is_low = power[j] < consts[C_FIXED_THRESHOLD]
            at_floor = False
        else:
            thr = max(floor + consts[C_VOWEL_OVER_FLOOR], level - consts[C_VOWEL_UNDER_LEVEL])
            is_low = x < thr
            at_floor = (
                x < floor + consts[C_SILENCE_OVER_FLOOR]
                or x < level - consts[C_SILENCE_UNDER_LEVEL]
            )
        low_run = low_run + 1 if is_low else 0
        if is_low and (at_floor or low_run >= voiceless_run):
            per = 2
        elif is_low:
            per = 1
        else:
            per = 0
        periods[j] = per
        silence[j] = at_floor
        fj = f1[j]
        if closure_detect:
            peak = x
            if n_recent > 0:
                peak = recent[0]
                for k in range(1, n_recent):
                    peak = max(peak, recent[k])
            dip = x < peak - consts[C_CLOSURE_DIP]
            murmur = low_ratio[j] >= consts[C_CLOSURE_LOW_RATIO] and (
                not math.isfinite(fj) or fj <= consts[C_CLOSURE_MAX_F1]
            )
            closure[j] = at_floor or (dip and murmur)
        if not is_low:
            if n_recent == cap:
                for k in range(1, cap):
                    recent[k - 1] = recent[k]
                n_recent -= 1
            recent[n_recent] = x
            n_recent += 1
        elif n_recent >= cap:
            for k in range(1, cap):
                recent[k - 1] = recent[k]
            n_recent -= 1
        # gender=auto: the pitch votes up to and including this frame.
        if per == 0 and math.isfinite(f0[j]):
            if f0[j] >= consts[C_GENDER_SPLIT]:
                votes_f += 1
            else:
                votes_m += 1
        female = votes_f > votes_m if gender == 0 else gender == 2
        # Eq. 1 in the rotated log-formant plane, for vowel-like formants only.
        f2j = f2[j]
        hv = math.nan
        if (
            fj >= consts[C_F1_LO]
            and fj <= consts[C_F1_HI]
            and f2j >= consts[C_F2_LO]
            and f2j <= consts[C_F2_HI]
        ):
            c1 = consts[C_LOG_C1_FEMALE] if female else consts[C_LOG_C1_MALE]
            c2 = consts[C_LOG_C2_FEMALE] if female else consts[C_LOG_C2_MALE]
            d1 = math.log(fj) - c1
            d2 = math.log(f2j) - c2
            hv = 0.5 + consts[C_HEIGHT_SCALE] * (consts[C_SIN] * d2 + consts[C_COS] * d1)
        if per == 0 and math.isfinite(hv):
            h = hv
            last_vowel = h
        elif per == 2:
            h = consts[C_DECAY] * prev
        else:
            h = consts[C_ALPHA] * last_vowel
        heights[j] = h
        prev = h
    state[ST_LEVEL] = level
    state[ST_LOW_RUN] = low_run
    state[ST_LAST_VOWEL] = last_vowel
    state[ST_PREV] = prev
    state[ST_VOTES_F] = votes_f
    state[ST_VOTES_M] = votes_m
    state[ST_N_RECENT] = n_recent
    state[ST_N_HIST] = n_hist
    state[ST_HIST_POS] = pos
    return heights, closure, silence, periods, levels, floors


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


def warm_up() -> None:
    """Compile (or load from the cache) every kernel now."""
    r = np.zeros((1, 13))
    r[0, 0] = 1.0
    r[0, 1] = 0.5
    lpc_formants(r, 10000.0, 150.0, 600.0)
    x = np.zeros((1, 8))
    spectral_cues(x, np.ones((1, 9)), np.ones((1, 8)), 4, 1, 6, 1, 2, 3, 1.0, 1.0, 0.3)
    one = np.ones(1)
    st = np.zeros(TRACK_STATE)
    consts, flags = np.zeros(TRACK_CONSTS), np.zeros(4, np.int64)
    track(one, one, one, one, one, one, st, np.zeros(25), np.zeros(200), consts, flags)
    ones = np.ones(VISEME_CONSTS)  # (no scale of 0: numba raises on division by zero)
    viseme_cues(np.zeros((1, VISEME_FIELDS)), np.zeros((1, 18)), np.ones(6), np.zeros(18), ones, 54)
