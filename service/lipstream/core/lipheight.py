"""§3.1 of the paper: lip height from F1/F2 and power, then the ELT at ``fps``.

Two forms share the per-frame formulas:

* :func:`paper_elt` — offline, as printed: Table 1 with the fixed power threshold
  and whole-run lengths, whole-utterance normalisation to 0..1, 9-frame smoothing,
  downsampling by ``floor(100 · i / fps)``.  Used by the ``reference`` filter.
* the tracker (:mod:`lipstream.core.tracker`, many sessions a call) + :class:`EltStage`
  — causal, 100 Hz in, ``fps`` out, used by lipstream's filters.  Departures:

  D2  the power threshold follows the noise floor and the speech level (dB), so the
      same speech at −20 dB or in 20 dB SNR noise is classified alike; frames at the
      noise floor are voiceless at once (the paper needs 0.2 s of look-ahead to know).
      The floor is the background's: the minimum over unvoiced frames whose window is
      all sound (digital silence, the frames straddling it and voiced frames are no
      evidence of it).  An unvoiced frame while no background has been heard is its
      own floor, so steady noise after digital silence or at a stream start is the
      floor from its first frame, whatever its level.  Digital silence (0 dB) stays
      the floor while it is within the window unless a background was heard after it
      for CONFIRM_FRAMES before any voice: clean speech after digital silence is
      classified as it was.
  D3  smoothing over 5 frames instead of 9, so that 40–80 ms closures survive.
  D4  an acoustic closure detector (power dips with a low-band voice bar or nasal
      murmur, and silence) flags frames the filter must show closed.

Normalisation to 0..1 is not done here for the causal form: it is affine, so it
commutes with smoothing and decimation, and the filter applies it with its running
minimum and maximum over the frames it can see (:mod:`lipstream.core.streaming`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from lipstream.core import kernels
from lipstream.core.formants import FrameFeatures
from lipstream.core.params import (
    ANALYSIS_RATE_HZ,
    CENTRE_FORMANTS,
    HEIGHT_SCALE,
    ROTATION_DEG,
    Params,
)
from lipstream.core.tracker import GENDER_F0_SPLIT_HZ, VOICELESS_FRAMES, VOWEL_F1_HZ, VOWEL_F2_HZ

# The causal tracker is a stage of its own (lipstream.core.tracker); what callers of this
# module use of it stays reachable here.
from lipstream.core.tracker import LipHeightTracker as LipHeightTracker
from lipstream.core.tracker import Period as Period
from lipstream.core.tracker import TrackOut as TrackOut

FloatArray = npt.NDArray[np.float64]

_COS = math.cos(math.radians(ROTATION_DEG))
_SIN = math.sin(math.radians(ROTATION_DEG))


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
    per = LipHeightTracker(Params()).push(f).period
    low = per != Period.VOWEL
    return paper_periods(np.where(low, 0.0, 1.0), 0.5)


# ------------------------------------------------------------------------ causal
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
    Keeps at most ``2 · max(half, a) + 1`` frames of history (plus a push's frames), in
    one array of fields (``kernels.E_*`` rows) and one of bands; a push is one
    ``kernels.elt_push`` call (the mean in numpy's summation order, so the heights are
    ``np.mean``'s).  :attr:`fields` and :attr:`bands` hold the fields and bands of the
    frames the last push returned, for stages that read them as arrays
    (``LimitedFilter.push_many``).

    ``subframes`` (P): each output frame also comes as it would read 100 Hz frame
    ``j - d`` for ``d`` = 1 .. P (:attr:`sub_fields`, :attr:`sub_bands`; D11 listens
    for a closure between two output frames there: ``labial.SUBFRAMES``), for P more
    frames of history.
    """

    def __init__(self, p: Params, subframes: int = 0) -> None:
        self.p = p
        self.half = p.smoothing // 2
        self.a = ANALYSIS_RATE_HZ // (2 * p.fps)
        self.reach = max(self.half, self.a)
        self.subframes = subframes
        self._params = np.array(
            [p.fps, ANALYSIS_RATE_HZ, self.half, self.a, self.reach, subframes], dtype=np.int64
        )
        self._state = np.zeros(kernels.ELT_STATE, dtype=np.int64)
        #: the buffers' usual size (frames): the history and a push of up to 120 ms
        self._capacity = 2 * self.reach + 1 + subframes + 12
        self._buf: FloatArray = np.zeros((kernels.ELT_FIELDS, 0))
        # (capacity, bands) float32, as EltFrame.bands (from the first push)
        self._band_buf: npt.NDArray[np.float32] | None = None
        #: ``(n, kernels.ELT_FIELDS)``: the fields of the frames the last push returned.
        self.fields: FloatArray = np.zeros((0, kernels.ELT_FIELDS))
        #: ``(n, bands)`` float32: their bands (the frames' ``bands`` are its rows).
        self.bands: npt.NDArray[np.float32] = np.zeros((0, 0), np.float32)
        #: ``(n, P, kernels.ELT_FIELDS)`` and ``(n, P, bands)``: their sub-frames'.
        self.sub_fields: FloatArray = np.zeros((0, subframes, kernels.ELT_FIELDS))
        self.sub_bands: npt.NDArray[np.float32] = np.zeros((0, subframes, 0), np.float32)

    @property
    def next_out(self) -> int:
        """The index of the next output frame."""
        return int(self._state[kernels.ES_NEXT_OUT])

    def push(
        self, tr: TrackOut, f: FrameFeatures, final_total: int | None = None
    ) -> list[EltFrame]:
        """Add 100 Hz frames; with ``final_total`` set (flush), emit every output
        frame whose 100 Hz frame exists, shrinking the neighbourhoods at the end."""
        bands = f.bands
        m = len(tr.height)
        need = int(self._state[kernels.ES_HELD]) + m
        cap = self._buf.shape[1]
        if self._band_buf is None or cap < need:
            self._grow(max(need, 2 * cap, self._capacity), bands.shape[1])
        elif cap > 4 * self._capacity and need <= self._capacity:
            self._grow(self._capacity, bands.shape[1])  # after a long push: give it back
        assert self._band_buf is not None
        first = self.next_out
        fields, out_bands, sub, sub_bands = kernels.elt_push(
            self._buf,
            self._band_buf,
            self._state,
            self._params,
            -1 if final_total is None else final_total,
            tr.height,
            tr.closure,
            tr.silence,
            tr.period,
            f.f1,
            f.f2,
            power_db(f.band_power),
            f.low_ratio,
            f.high_ratio,
            f.f0,
            f.voicing,
            tr.level_db,
            tr.floor_db,
            bands,
        )
        self.fields, self.bands = fields, out_bands
        self.sub_fields, self.sub_bands = sub, sub_bands
        if not fields.shape[0]:
            return []
        return elt_frames(range(first, first + fields.shape[0]), fields, out_bands)

    def _grow(self, capacity: int, n_bands: int) -> None:
        """Room for ``capacity`` frames (the held ones kept)."""
        held = int(self._state[kernels.ES_HELD])
        buf = np.zeros((kernels.ELT_FIELDS, capacity))
        buf[:, :held] = self._buf[:, :held]
        band_buf = np.zeros((capacity, n_bands), np.float32)
        if self._band_buf is not None:
            band_buf[:held] = self._band_buf[:held]
        self._buf, self._band_buf = buf, band_buf


def elt_frames(
    indices: Sequence[int], fields: FloatArray, bands: npt.NDArray[np.float32]
) -> list[EltFrame]:
    """ELT frames from rows of fields and bands as ``EltStage`` holds them (the inverse of
    :func:`elt_fields`), frame ``k`` given the index ``indices[k]``."""
    return [
        EltFrame(i, h, cl != 0.0, si != 0.0, int(pe), a1, a2, d, lr, hr, p0, v, le, fl, b)
        for i, (h, cl, si, pe, a1, a2, d, lr, hr, p0, v, le, fl), b in zip(
            indices, fields.tolist(), bands, strict=True
        )
    ]


def elt_fields(frames: Sequence[EltFrame]) -> FloatArray:
    """The fields of ELT frames as ``EltStage.fields`` holds them: ``(n, kernels.ELT_FIELDS)``."""
    rows = [
        (
            f.height,
            f.closure,
            f.silence,
            f.period,
            f.f1,
            f.f2,
            f.power_db,
            f.low_ratio,
            f.high_ratio,
            f.f0,
            f.voicing,
            f.level_db,
            f.floor_db,
        )
        for f in frames
    ]
    return np.array(rows, dtype=np.float64).reshape(len(rows), kernels.ELT_FIELDS)
