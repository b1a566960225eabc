"""§3.1 of the paper: lip height from F1/F2 and power, then the ELT at ``fps``.

Two forms share the per-frame formulas:

* :func:`paper_elt` — offline, as printed: Table 1 with the fixed power threshold
  and whole-run lengths, whole-utterance normalisation to 0..1, 9-frame smoothing,
  downsampling by ``floor(100 · i / fps)``.  Used by the ``reference`` filter.
* :class:`LipHeightTracker` + :class:`EltStage` — causal, 100 Hz in, ``fps`` out,
  used by lipstream's filters.  Departures:

  D2  the power threshold follows the noise floor and the speech level (dB), so the
      same speech at −20 dB or in 20 dB SNR noise is classified alike; frames at the
      noise floor are voiceless at once (the paper needs 0.2 s of look-ahead to know).
  D3  smoothing over 5 frames instead of 9, so that 40–80 ms closures survive.
  D4  an acoustic closure detector (power dips with a low-band voice bar or nasal
      murmur, and silence) flags frames the filter must show closed.

Normalisation to 0..1 is not done here for the causal form: it is affine, so it
commutes with smoothing and decimation, and the filter applies it with its running
minimum and maximum over the frames it can see (:mod:`lipstream.core.streaming`).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from lipstream.core.formants import FrameFeatures
from lipstream.core.params import (
    ANALYSIS_RATE_HZ,
    CENTRE_FORMANTS,
    HEIGHT_SCALE,
    ROTATION_DEG,
    VOICELESS_S,
    Params,
)

FloatArray = npt.NDArray[np.float64]

_COS = math.cos(math.radians(ROTATION_DEG))
_SIN = math.sin(math.radians(ROTATION_DEG))
VOICELESS_FRAMES = round(VOICELESS_S * ANALYSIS_RATE_HZ)  # 20 frames at 100 Hz

#: gender=auto: median pitch at or above this is taken as a female voice.
GENDER_F0_SPLIT_HZ = 165.0

# D2, adaptive power classification (dB of the paper's int16 mean square).
FLOOR_WINDOW = 200  # frames (2 s) of minimum statistics for the noise floor
LEVEL_DECAY_DB = 0.05  # per frame: the speech-level peak tracker falls 5 dB/s
VOWEL_OVER_FLOOR_DB = 10.0
VOWEL_UNDER_LEVEL_DB = 20.0
SILENCE_OVER_FLOOR_DB = 6.0
SILENCE_UNDER_LEVEL_DB = 45.0
# D4, closure detector.
CLOSURE_DIP_DB = 8.0  # below the recent vowel peak
CLOSURE_LOW_RATIO = 0.80  # share of energy below 400 Hz (voice bar / nasal murmur)
CLOSURE_MAX_F1 = 400.0
RECENT_PEAK_FRAMES = 25  # 250 ms of history for "the neighbouring vowel"
# Ishi et al.'s "restrictions to distinguish between vowels and consonants" (§3.1):
# a loud frame counts as a vowel only if its formants lie in the vowel space.
VOWEL_F1_HZ = (200.0, 1200.0)
VOWEL_F2_HZ = (550.0, 3200.0)


class Period(enum.IntEnum):
    """Table 1 of the paper: what a 10 ms frame is, by its power."""

    VOWEL = 0
    CONSONANT = 1
    VOICELESS = 2


def height_from_formants(f1: FloatArray, f2: FloatArray, gender: str) -> FloatArray:
    """Eq. 1: ``0.5 + 0.5 · logF1′``, logF1′ after the 25° counter-clockwise rotation.

    The vowel plane has log F2 on the horizontal axis and log F1 on the vertical one,
    both centred on the gender's centre formants; rotating the axes by 25° makes the
    new vertical axis logF1′ = sin 25° · Δlog F2 + cos 25° · Δlog F1.  With natural
    logs, /a/ lands near 0.64, /e/ 0.47, /o/ 0.40, /i/ 0.33, /u/ 0.18 (male centre).
    """
    c1, c2 = CENTRE_FORMANTS[gender]
    d1 = np.log(f1) - math.log(c1)
    d2 = np.log(f2) - math.log(c2)
    return 0.5 + HEIGHT_SCALE * (_SIN * d2 + _COS * d1)


def vowel_like(f1: FloatArray, f2: FloatArray) -> npt.NDArray[np.bool_]:
    """Formants inside the vowel space (NaN → False)."""
    with np.errstate(invalid="ignore"):
        return (
            (f1 >= VOWEL_F1_HZ[0])
            & (f1 <= VOWEL_F1_HZ[1])
            & (f2 >= VOWEL_F2_HZ[0])
            & (f2 <= VOWEL_F2_HZ[1])
        )


def power_db(power: FloatArray) -> FloatArray:
    return 10.0 * np.log10(power + 1.0)


# ------------------------------------------------------------------------ offline
def paper_periods(power: FloatArray, threshold: float) -> npt.NDArray[np.int64]:
    """Table 1 offline: below-threshold runs shorter than 0.2 s are consonants."""
    low = power < threshold
    out = np.where(low, Period.CONSONANT, Period.VOWEL).astype(np.int64)
    n = len(low)
    i = 0
    while i < n:
        if low[i]:
            j = i
            while j < n and low[j]:
                j += 1
            if j - i >= VOICELESS_FRAMES:
                out[i:j] = Period.VOICELESS
            i = j
        else:
            i += 1
    return out


def raw_heights(
    f: FrameFeatures, periods: npt.NDArray[np.int64], gender: str, alpha: float, decay: float
) -> FloatArray:
    """Per-frame lip height before normalisation (§3.1), for known periods."""
    hv = np.where(vowel_like(f.f1, f.f2), height_from_formants(f.f1, f.f2, gender), np.nan)
    out = np.zeros(len(periods))
    last_vowel = 0.0
    prev = 0.0
    for j, per in enumerate(periods):
        if per == Period.VOWEL and math.isfinite(hv[j]):
            h = float(hv[j])
            last_vowel = h
        elif per == Period.VOICELESS:
            h = decay * prev
        else:
            h = alpha * last_vowel
        out[j] = h
        prev = h
    return out


def decimate_index(i: int, fps: int) -> int:
    """§3.1: the i-th ELT value is the floor(100 · i / fps)-th 100 Hz value."""
    return (ANALYSIS_RATE_HZ * i) // fps


def smooth_centered(h: FloatArray, size: int) -> FloatArray:
    """Centred moving average of ``size`` frames; shrinks at the ends."""
    if size <= 1 or h.size == 0:
        return h.copy()
    half = size // 2
    c = np.concatenate([[0.0], np.cumsum(h)])
    n = h.size
    idx = np.arange(n)
    lo = np.maximum(0, idx - half)
    hi = np.minimum(n, idx + half + 1)
    out: FloatArray = (c[hi] - c[lo]) / (hi - lo)
    return out


def decide_gender(f0: FloatArray) -> str:
    """gender=auto: median pitch of voiced frames against 165 Hz (male if none)."""
    v = f0[np.isfinite(f0)]
    if v.size == 0:
        return "male"
    return "female" if float(np.median(v)) >= GENDER_F0_SPLIT_HZ else "male"


def paper_elt(f: FrameFeatures, p: Params, n_out: int) -> FloatArray:
    """The ELT of §3.1 as printed, offline, at ``p.fps``: shape ``(n_out,)``, 0..1."""
    gender = decide_gender(f.f0) if p.gender == "auto" else p.gender
    if p.power == "fixed":
        periods = paper_periods(f.power, p.power_threshold)
    else:
        periods = adaptive_periods_offline(f)
    h = raw_heights(f, periods, gender, p.alpha, p.decay)
    lo, hi = (float(h.min()), float(h.max())) if h.size else (0.0, 1.0)
    hn = (h - lo) / (hi - lo) if hi > lo else np.zeros_like(h)
    hs = smooth_centered(hn, p.smoothing)
    idx = np.minimum([decimate_index(i, p.fps) for i in range(n_out)], max(0, hs.size - 1))
    return hs[idx] if hs.size else np.zeros(n_out)


def adaptive_periods_offline(f: FrameFeatures) -> npt.NDArray[np.int64]:
    """The paper's Table 1 with the adaptive threshold of D2 (used with --reference
    --power adaptive, to separate the effect of the threshold from the filter)."""
    t = LipHeightTracker(Params())
    per, _, _, _, _ = t.classify(f)
    low = per != Period.VOWEL
    return paper_periods(np.where(low, 0.0, 1.0), 0.5)


# ------------------------------------------------------------------------ causal
def _running_floor(old: FloatArray, new: FloatArray) -> FloatArray:
    """Noise floor: for each of ``new``, the minimum of it and the FLOOR_WINDOW − 1
    values before it (``old`` holds the previous ones, the newest last)."""
    m = new.size
    if m >= FLOOR_WINDOW:
        padded = np.concatenate([np.full(FLOOR_WINDOW - 1, np.inf), old, new])
        windows = np.lib.stride_tricks.sliding_window_view(padded, FLOOR_WINDOW)
        out: FloatArray = windows[old.size : old.size + m].min(axis=1)
        return out
    # Frame j's window is tail[j:] plus new[:j + 1]: a suffix minimum
    # of the old values and a prefix minimum of the new ones.
    tail = old[-(FLOOR_WINDOW - 1) :]
    tail = np.concatenate([np.full(FLOOR_WINDOW - 1 - tail.size, np.inf), tail])
    suffix = np.minimum.accumulate(tail[::-1])[::-1]  # suffix[i] = min(tail[i:])
    old_part = np.append(suffix, np.inf)[:m]
    out = np.minimum(old_part, np.minimum.accumulate(new))
    return out


@dataclass(frozen=True, slots=True)
class TrackOut:
    """What :meth:`LipHeightTracker.push` gives per 100 Hz frame (arrays of length m)."""

    height: FloatArray
    closure: npt.NDArray[np.bool_]
    silence: npt.NDArray[np.bool_]
    period: npt.NDArray[np.int64]
    level_db: FloatArray
    floor_db: FloatArray


class LipHeightTracker:
    """Causal §3.1 at 100 Hz with D2 and D4.  ``push(features)`` → per-frame arrays.

    State (all O(1) or bounded): the last 2 s of frame power for the noise floor,
    the speech-level tracker, the last vowel height, the previous height, the length
    of the current low-power run, pitch votes for gender=auto.
    """

    def __init__(self, p: Params) -> None:
        self.p = p
        self._hist_db: FloatArray = np.zeros(0)
        self._level = -math.inf
        self._recent_vowel_db: list[float] = []  # dB of recent vowel frames (≤ 25)
        self._low_run = 0
        self._last_vowel = 0.0
        self._prev = 0.0
        self._votes_f = 0
        self._votes_m = 0

    @property
    def gender(self) -> str:
        if self.p.gender != "auto":
            return self.p.gender
        return "female" if self._votes_f > self._votes_m else "male"

    def classify(
        self, f: FrameFeatures
    ) -> tuple[
        npt.NDArray[np.int64], npt.NDArray[np.bool_], npt.NDArray[np.bool_], FloatArray, FloatArray
    ]:
        """Periods (Table 1, causal), closure flags (D4), silence flags, and the
        speech level and noise floor (dB) at each frame."""
        m = len(f)
        db = power_db(f.band_power)
        per = np.zeros(m, dtype=np.int64)
        closure = np.zeros(m, dtype=bool)
        silence = np.zeros(m, dtype=bool)
        levels = np.zeros(m)
        hist = np.concatenate([self._hist_db, db])
        if m == 0:
            return per, closure, silence, levels, np.zeros(0)
        floors = _running_floor(self._hist_db, db)
        # The rest is a recursion over frames; plain floats are faster than numpy scalars.
        db_l, floor_l = db.tolist(), floors.tolist()
        power_l, lr_l, f1_l = f.power.tolist(), f.low_ratio.tolist(), f.f1.tolist()
        fixed = self.p.power == "fixed"
        recent = self._recent_vowel_db
        for j in range(m):
            x = db_l[j]
            floor = floor_l[j]
            self._level = max(x, self._level - LEVEL_DECAY_DB)
            levels[j] = self._level
            if fixed:
                is_low = power_l[j] < self.p.power_threshold
                at_floor = False
            else:
                thr = max(floor + VOWEL_OVER_FLOOR_DB, self._level - VOWEL_UNDER_LEVEL_DB)
                is_low = x < thr
                at_floor = (
                    x < floor + SILENCE_OVER_FLOOR_DB or x < self._level - SILENCE_UNDER_LEVEL_DB
                )
            self._low_run = self._low_run + 1 if is_low else 0
            if is_low and (at_floor or self._low_run >= VOICELESS_FRAMES):
                per[j] = Period.VOICELESS
            elif is_low:
                per[j] = Period.CONSONANT
            else:
                per[j] = Period.VOWEL
            silence[j] = at_floor
            if self.p.closure_detect:
                peak = max(recent) if recent else x
                dip = x < peak - CLOSURE_DIP_DB
                f1 = f1_l[j]
                murmur = lr_l[j] >= CLOSURE_LOW_RATIO and (
                    not math.isfinite(f1) or f1 <= CLOSURE_MAX_F1
                )
                closure[j] = at_floor or (dip and murmur)
            if not is_low:
                recent.append(x)
                if len(recent) > RECENT_PEAK_FRAMES:
                    del recent[0]
            elif len(recent) >= RECENT_PEAK_FRAMES:
                del recent[0]
        self._hist_db = hist[-FLOOR_WINDOW:]
        return per, closure, silence, levels, floors

    def push(self, f: FrameFeatures) -> TrackOut:
        """Raw heights, closure/silence flags, periods, level and floor of these frames."""
        per, closure, silence, levels, floors = self.classify(f)
        m = len(f)
        # gender=auto: each frame uses the pitch votes up to and including itself, so
        # the decision does not depend on how the audio was split into chunks.
        if self.p.gender == "auto":
            voiced = np.isfinite(f.f0) & (per == Period.VOWEL)
            with np.errstate(invalid="ignore"):
                vf = np.cumsum(voiced & (f.f0 >= GENDER_F0_SPLIT_HZ)) + self._votes_f
                vm = np.cumsum(voiced & (f.f0 < GENDER_F0_SPLIT_HZ)) + self._votes_m
            female = (vf > vm).tolist()
            if m:
                self._votes_f, self._votes_m = int(vf[-1]), int(vm[-1])
        else:
            female = [self.p.gender == "female"] * m
        ok = vowel_like(f.f1, f.f2)
        hv_m = np.where(ok, height_from_formants(f.f1, f.f2, "male"), np.nan).tolist()
        hv_f = np.where(ok, height_from_formants(f.f1, f.f2, "female"), np.nan).tolist()
        per_l = per.tolist()
        out = np.zeros(m)
        alpha, decay = self.p.alpha, self.p.decay
        for j in range(m):
            hv = hv_f[j] if female[j] else hv_m[j]
            if per_l[j] == Period.VOWEL and math.isfinite(hv):
                h = hv
                self._last_vowel = h
            elif per_l[j] == Period.VOICELESS:
                h = decay * self._prev
            else:
                h = alpha * self._last_vowel
            out[j] = h
            self._prev = h
        return TrackOut(out, closure, silence, per, levels, floors)


@dataclass(frozen=True, slots=True)
class EltFrame:
    """One output-rate frame of the ELT with the cues the filter and visemes use."""

    index: int
    height: float  # smoothed raw lip height (not yet normalised)
    closure: bool  # D4: some 100 Hz frame within ±half an output frame is closed
    silence: bool  # at the noise floor for the whole neighbourhood
    period: int  # Table 1 class of the decimated 100 Hz frame
    f1: float
    f2: float
    power_db: float
    low_ratio: float
    high_ratio: float
    f0: float = math.nan
    voicing: float = 0.0
    level_db: float = 0.0  # speech-level tracker (dB) at this frame, for relative power
    floor_db: float = 0.0  # noise floor (dB) at this frame
    #: formants.FrameFeatures.bands of the frame, float32 ``(N_BANDS,)`` (compact:
    #: the filter and viseme stage hold a second of these frames per session)
    bands: npt.NDArray[np.float32] = field(default_factory=lambda: np.zeros(0, np.float32))


class EltStage:
    """Smoothing (centred, ``smoothing`` frames) and decimation to ``fps``, causal.

    Output frame ``i`` reads 100 Hz frame ``j = floor(100 i / fps)`` and the cue
    neighbourhood ``[j - a, j + a]`` with ``a = floor(50 / fps)``; it is emitted as
    soon as 100 Hz frame ``j + max(half, a)`` exists (``half = smoothing // 2``).
    Keeps at most ``2 · max(half, a) + 1`` frames of history.
    """

    def __init__(self, p: Params) -> None:
        self.p = p
        self.half = p.smoothing // 2
        self.a = ANALYSIS_RATE_HZ // (2 * p.fps)
        self.reach = max(self.half, self.a)
        self.next_out = 0
        self._base = 0  # 100 Hz index of _h[0]
        self._h: FloatArray = np.zeros(0)
        self._cl: npt.NDArray[np.bool_] = np.zeros(0, dtype=bool)
        self._si: npt.NDArray[np.bool_] = np.zeros(0, dtype=bool)
        self._per: npt.NDArray[np.int64] = np.zeros(0, dtype=np.int64)
        self._lev: FloatArray = np.zeros(0)
        self._flo: FloatArray = np.zeros(0)
        self._feat: FrameFeatures | None = None
        self._n = 0  # 100 Hz frames received

    def push(
        self, tr: TrackOut, f: FrameFeatures, final_total: int | None = None
    ) -> list[EltFrame]:
        """Add 100 Hz frames; with ``final_total`` set (flush), emit every output
        frame whose 100 Hz frame exists, shrinking the neighbourhoods at the end."""
        self._h = np.concatenate([self._h, tr.height])
        self._cl = np.concatenate([self._cl, tr.closure])
        self._si = np.concatenate([self._si, tr.silence])
        self._per = np.concatenate([self._per, tr.period])
        self._lev = np.concatenate([self._lev, tr.level_db])
        self._flo = np.concatenate([self._flo, tr.floor_db])
        self._feat = f if self._feat is None else FrameFeatures.concat([self._feat, f])
        self._n += len(tr.height)
        out: list[EltFrame] = []
        while True:
            i = self.next_out
            j = decimate_index(i, self.p.fps)
            if final_total is None:
                if j + self.reach >= self._n:
                    break
            elif i >= final_total:
                break
            j = min(j, self._n - 1)
            out.append(self._frame(i, j))
            self.next_out += 1
        self._trim()
        return out

    def _frame(self, i: int, j: int) -> EltFrame:
        b = self._base
        lo = max(0, j - self.half) - b
        hi = min(self._n, j + self.half + 1) - b
        height = float(self._h[lo:hi].mean())
        clo = max(0, j - self.a) - b
        chi = min(self._n, j + self.a + 1) - b
        f = self._feat
        assert f is not None
        k = j - b
        return EltFrame(
            index=i,
            height=height,
            closure=bool(self._cl[clo:chi].any()),
            silence=bool(self._si[clo:chi].all()),
            period=int(self._per[k]),
            f1=float(f.f1[k]),
            f2=float(f.f2[k]),
            power_db=float(power_db(f.band_power[k : k + 1])[0]),
            low_ratio=float(f.low_ratio[k]),
            high_ratio=float(f.high_ratio[k]),
            f0=float(f.f0[k]),
            voicing=float(f.voicing[k]),
            level_db=float(self._lev[k]),
            floor_db=float(self._flo[k]),
            bands=f.bands[k].astype(np.float32),
        )

    def _trim(self) -> None:
        j_next = decimate_index(self.next_out, self.p.fps)
        keep_from = max(0, j_next - self.reach)
        drop = keep_from - self._base
        if drop > 0:
            self._h = self._h[drop:]
            self._cl = self._cl[drop:]
            self._si = self._si[drop:]
            self._per = self._per[drop:]
            self._lev = self._lev[drop:]
            self._flo = self._flo[drop:]
            assert self._feat is not None
            ff = self._feat
            self._feat = FrameFeatures(*(getattr(ff, n)[drop:] for n in FrameFeatures.__slots__))
            self._base = keep_from
