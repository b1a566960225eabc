"""The tracker stage: causal §3.1 at 100 Hz with D2 and D4, for many sessions in one call.

Theory of operation
-------------------
Each 100 Hz frame of a stream gets, from its features (``formants.FrameFeatures``) and
the stream's state so far: a raw lip height, whether it is a closure (D4) or silence,
its period (Table 1: vowel, consonant, voiceless), and the speech level and noise floor
(dB) it was judged against.  Per frame ``j`` of a session, in this order:

1. ``x``, the band power in dB.  The frame is *evidence of the background* when it is
   unvoiced and its 32 ms window is all sound: not digital silence (power at most
   :data:`DIGITAL_SILENCE_POWER`) nor within :data:`PARTIAL_FRAMES` after it or after the
   stream start.  Its dB goes into a ring of the last :data:`FLOOR_WINDOW` frames (+inf
   where it is no evidence).
2. The noise floor (D2) is the minimum of that ring; with none heard, an unvoiced frame
   is its own floor.  Digital silence (0 dB) stays the floor while it is in the window
   and no background was confirmed after it (:data:`CONFIRM_FRAMES` of it before any
   voice): for a voiced frame then, and for an unvoiced one once a voice has been heard
   since the silence; a voiced frame with no background heard has 0 dB too.
3. The speech level is a peak tracker falling :data:`LEVEL_DECAY_DB` a frame.  A frame
   is low (not a vowel) when ``x`` is under both the floor + 10 dB and the level − 20 dB
   (or, with ``power="fixed"``, the paper's threshold); a low frame at the floor
   (silence) or in a low run of :data:`VOICELESS_FRAMES` is voiceless, else a consonant.
4. D4: a closure is silence, or a dip of :data:`CLOSURE_DIP_DB` under the loudest of the
   last :data:`RECENT_PEAK_FRAMES` vowel frames with a voice bar or nasal murmur
   (low-band ratio, low or no F1).
5. gender=auto counts the pitch votes of vowel frames up to and including this one (so
   the decision does not depend on how the audio was split into chunks); Eq. 1 gives the
   height of a vowel-like frame, in the gender's rotated log-formant plane.  A vowel
   frame's height is that; a voiceless one decays the previous height by ``decay``; any
   other is ``alpha`` times the last vowel's.

The state of a session is one record of :data:`STATE` (its settings from the ``Params``
too), of fixed size; a :class:`Table` holds many sessions' records, one slot each, kept
across ticks.  :func:`track_loop` takes the records, the slots of the sessions that have
new frames, and where each one's frames are in the stacked feature columns (a start and
a count), and advances every record in place: one call per server tick for all of them,
on the features as the batched analysis stacked them (``lipstream.core.batch.track_many``);
a single session is the same call on its one slot (:class:`LipHeightTracker`, which
``Session`` runs for its own pushes, in a table of its own until a server moves it).
:func:`track` is the call for an array of records with their frames in order.

Two forms of the one recursion: :func:`track_numpy` is written over arrays, one step per
frame for all sessions at once (vectorised over sessions); :func:`track`, which runs, is
the same steps compiled (numba), session by session, frame by frame.  Compiled is faster
at every tick size measured, one session to a thousand (bench/RESULTS.md, "The tracker
stage, batched across sessions").  ``tests/core/test_tracker.py`` checks the two give the
same bits, frame for frame, for many sessions batched with different chunkings, genders,
settings and rates, and against the tracker the compiled loop first replaced.
"""

from __future__ import annotations

import enum
import math
import weakref
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from lipstream.core.formants import FrameFeatures
from lipstream.core.kernels import _jit
from lipstream.core.params import (
    ANALYSIS_RATE_HZ,
    CENTRE_FORMANTS,
    HEIGHT_SCALE,
    HOP_S,
    ROTATION_DEG,
    VOICELESS_S,
    WINDOW_S,
    Params,
)

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]


class Period(enum.IntEnum):
    """Table 1 of the paper: what a 10 ms frame is, by its power."""

    VOWEL = 0
    CONSONANT = 1
    VOICELESS = 2


VOICELESS_FRAMES = round(VOICELESS_S * ANALYSIS_RATE_HZ)  # 20 frames at 100 Hz

#: gender=auto: median pitch at or above this is taken as a female voice.
GENDER_F0_SPLIT_HZ = 165.0

# D2, adaptive power classification (dB of the paper's int16 mean square).
FLOOR_WINDOW = 200  # frames (2 s) of minimum statistics for the noise floor
#: A frame whose mean square (int16²) is at most this is digital silence (exact zeros:
#: one ±1 LSB sample in a window is already 0.002).  It is no evidence of the
#: background, so a steady noise that follows it is the floor from its first frame
#: instead of reading 40–60 dB above a floor of nothing.
DIGITAL_SILENCE_POWER = 1e-4
#: Frames after a digitally silent one (or the stream start) whose 32 ms window still
#: holds some of it (floor(WINDOW_S / HOP_S)): weaker than the sound that follows, they
#: are no evidence of the floor either.
PARTIAL_FRAMES = int(WINDOW_S / HOP_S)
#: After digital silence, an unvoiced sound heard for this many frames (0.2 s) before
#: any voice is a background (a noise, not the fricative or aspiration a word may start
#: with); until then, and once a voice has come first, digital silence stays the floor.
CONFIRM_FRAMES = 20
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

#: ``gender`` of a record: the pitch votes decide, or the setting.
GENDER_AUTO, GENDER_MALE, GENDER_FEMALE = 0, 1, 2
_GENDERS = {"auto": GENDER_AUTO, "male": GENDER_MALE, "female": GENDER_FEMALE}

#: One session's tracker: its settings, then its state.
#:
#: Settings (from ``Params`` and ``params.py``; in the record, not module constants, so
#: that the compiled loop reads no other module's values): ``fixed_power`` (the paper's
#: fixed threshold instead of D2) with ``power_threshold``, ``closure_detect`` (D4),
#: ``gender`` (:data:`GENDER_AUTO` ...), ``alpha`` and ``decay`` (§3.1),
#: ``voiceless_run`` and ``partial_frames`` (frames), and Eq. 1's ``height_scale``,
#: ``rotation_sin`` and ``rotation_cos`` and the log centre formants ``log_centre``
#: (rows male, female; columns F1, F2).
#:
#: State: the speech ``level`` (dB, -inf before the first frame), the ``low_run`` (frames),
#: the ``last_vowel`` height and the ``prev``-ious height, the pitch votes
#: ``votes_female`` and ``votes_male``; ``recent`` the dB of the last vowel frames, oldest
#: first, ``n_recent`` of them; ``hist`` the ring of the last frames' dB for the floor
#: (+inf: no evidence of the background), ``n_hist`` filled, next write at ``hist_pos``;
#: ``since_zero`` the frames since digital silence (up to FLOOR_WINDOW: none in the
#: window), ``voice_seen`` whether a voiced frame came since, ``pre_voice`` the background
#: frames before it (up to CONFIRM_FRAMES).
STATE = np.dtype(
    [
        ("fixed_power", np.bool_),
        ("power_threshold", np.float64),
        ("closure_detect", np.bool_),
        ("gender", np.int64),
        ("alpha", np.float64),
        ("decay", np.float64),
        ("voiceless_run", np.int64),
        ("partial_frames", np.int64),
        ("height_scale", np.float64),
        ("rotation_sin", np.float64),
        ("rotation_cos", np.float64),
        ("log_centre", np.float64, (2, 2)),
        ("level", np.float64),
        ("low_run", np.int64),
        ("last_vowel", np.float64),
        ("prev", np.float64),
        ("votes_female", np.int64),
        ("votes_male", np.int64),
        ("n_recent", np.int64),
        ("recent", np.float64, (RECENT_PEAK_FRAMES,)),
        ("n_hist", np.int64),
        ("hist_pos", np.int64),
        ("hist", np.float64, (FLOOR_WINDOW,)),
        ("since_zero", np.int64),
        ("voice_seen", np.bool_),
        ("pre_voice", np.int64),
    ]
)


def new_state(p: Params) -> npt.NDArray[np.void]:
    """A fresh session's record for ``p``: shape ``(1,)`` of :data:`STATE`."""
    s = np.zeros(1, STATE)
    s["fixed_power"] = p.power == "fixed"
    s["power_threshold"] = p.power_threshold
    s["closure_detect"] = bool(p.closure_detect)
    s["gender"] = _GENDERS[p.gender]
    s["alpha"], s["decay"] = p.alpha, p.decay
    s["voiceless_run"] = VOICELESS_FRAMES
    s["partial_frames"] = PARTIAL_FRAMES
    s["height_scale"] = HEIGHT_SCALE
    s["rotation_sin"] = math.sin(math.radians(ROTATION_DEG))
    s["rotation_cos"] = math.cos(math.radians(ROTATION_DEG))
    s["log_centre"] = [[math.log(c) for c in CENTRE_FORMANTS[g]] for g in ("male", "female")]
    s["level"] = -math.inf
    s["since_zero"] = FLOOR_WINDOW  # no digital silence yet
    return s


def gender_of(state: np.void) -> str:
    """The gender a session's record decides now (``male`` before any vote)."""
    if state["gender"] != GENDER_AUTO:
        return "female" if state["gender"] == GENDER_FEMALE else "male"
    return "female" if state["votes_female"] > state["votes_male"] else "male"


@dataclass(slots=True)
class TrackOut:
    """What the tracker gives per 100 Hz frame (arrays of length m).

    (Not frozen: a server's tick splits one per session off the tick's outputs
    (:meth:`rows`), and a frozen dataclass's ``__init__`` costs 1 µs of the 1.9.)"""

    height: FloatArray
    closure: BoolArray
    silence: BoolArray
    period: IntArray
    level_db: FloatArray
    floor_db: FloatArray

    def __len__(self) -> int:
        return int(self.height.shape[0])

    def rows(self, start: int, stop: int) -> TrackOut:
        """Frames ``start:stop`` (views, no copy)."""
        a, b = start, stop
        return TrackOut(
            self.height[a:b],
            self.closure[a:b],
            self.silence[a:b],
            self.period[a:b],
            self.level_db[a:b],
            self.floor_db[a:b],
        )


def _check(states: npt.NDArray[np.void], f: FrameFeatures, counts: IntArray) -> None:
    if states.dtype != STATE or states.ndim != 1:
        raise ValueError(f"track: states must be a 1-D array of STATE, not {states.dtype}")
    if counts.shape != states.shape or (counts < 0).any() or int(counts.sum()) != len(f):
        raise ValueError(
            f"track: counts={counts.tolist()!r} for {states.shape[0]} sessions and {len(f)} frames"
        )


def track(states: npt.NDArray[np.void], f: FrameFeatures, counts: IntArray) -> TrackOut:
    """The next ``counts[s]`` frames of each session ``s``: its outputs, its state advanced.

    ``states``: ``(n,)`` records of :data:`STATE`, updated in place; ``f``: the sessions'
    new frames stacked in session order (``counts.sum()`` rows); ``counts`` ``(n,)``
    int64 (0: a session without new frames, left as it was).  Returns the outputs of
    every row of ``f``, in its order (session ``s``'s are rows ``counts[:s].sum()`` on).
    (The server's tick calls :func:`track_loop` itself, on a :class:`Table` and the
    slots of the sessions in it: ``batch.track_many``.)

    ``states`` is best made with :data:`STATE` itself (:func:`new_state`, ``np.empty(n,
    STATE)``): ``np.concatenate`` of records makes an equal copy of the dtype, and numba
    then works out the record type again at every call (about 3 µs).
    """
    if states.dtype is not STATE and states.dtype != STATE:
        raise ValueError(f"track: states must be an array of STATE, not {states.dtype}")
    counts = np.asarray(counts, np.int64)
    if counts.ndim != 1 or counts.shape != states.shape or int(counts.sum()) != len(f):
        raise ValueError(
            f"track: counts={counts.tolist()!r} for {states.shape[0]} sessions and {len(f)} frames"
        )
    starts = np.zeros_like(counts)
    np.cumsum(counts[:-1], out=starts[1:])
    return loop_rows(states, np.arange(states.shape[0], dtype=np.int64), starts, counts, f)


def loop_rows(
    records: npt.NDArray[np.void],
    slots: IntArray,
    starts: IntArray,
    counts: IntArray,
    f: FrameFeatures,
) -> TrackOut:
    """:func:`track_loop` on the six columns of ``f`` it reads: session ``s`` (record
    ``records[slots[s]]``) advances over rows ``starts[s] .. starts[s] + counts[s] - 1``."""
    c = np.ascontiguousarray
    return TrackOut(
        *track_loop(
            records,
            slots,
            starts,
            counts,
            c(f.band_power),
            c(f.power),
            c(f.low_ratio),
            c(f.f1),
            c(f.f2),
            c(f.f0),
        )
    )


@_jit
def track_loop(
    records: npt.NDArray[np.void],
    slots: IntArray,
    starts: IntArray,
    counts: IntArray,
    band_power: FloatArray,
    power: FloatArray,
    low_ratio: FloatArray,
    f1: FloatArray,
    f2: FloatArray,
    f0: FloatArray,
) -> tuple[FloatArray, BoolArray, BoolArray, IntArray, FloatArray, FloatArray]:
    """:func:`track_numpy`'s steps, compiled: session by session, frame by frame, in the
    same floating-point operations (``math.log10`` and ``math.log`` are the C library's,
    as numpy's are here: ``tests/core/test_tracker.py``).

    Session ``s`` is the record ``records[slots[s]]``, advanced in place over the frames
    ``starts[s] : starts[s] + counts[s]`` of the six feature columns it reads (``m``
    rows, contiguous); its outputs are the same rows of the six ``(m,)`` arrays returned
    (rows of no session are left unset).  ``records`` is a :class:`Table`'s (the server's
    tick: ``batch.track_many``, the features stacked as the analysis made them) or a
    session's own; made with STATE itself; ``slots``, ``starts``, ``counts`` int64, no
    slot twice."""
    m = band_power.shape[0]
    n = slots.shape[0]
    # numba does not check bounds: the indices and shapes are checked here, once.
    bad = (
        starts.shape[0] != n
        or counts.shape[0] != n
        or power.shape[0] != m
        or low_ratio.shape[0] != m
        or f1.shape[0] != m
        or f2.shape[0] != m
        or f0.shape[0] != m
    )
    for s in range(n if not bad else 0):
        if (
            counts[s] < 0
            or starts[s] < 0
            or starts[s] + counts[s] > m
            or slots[s] < 0
            or slots[s] >= records.shape[0]
        ):
            bad = True
    if bad:
        raise ValueError("track: slots, starts or counts inconsistent with the records or frames")
    height = np.empty(m)
    closure = np.zeros(m, dtype=np.bool_)
    silence = np.zeros(m, dtype=np.bool_)
    period = np.empty(m, dtype=np.int64)
    level_db = np.empty(m)
    floor_db = np.empty(m)
    for s in range(n):
        st = records[slots[s]]
        width = st.hist.shape[0]
        cap = st.recent.shape[0]
        for j in range(starts[s], starts[s] + counts[s]):
            x = 10.0 * math.log10(band_power[j] + 1.0)
            voiced = math.isfinite(f0[j])
            # 1. digital silence, and whether this frame is evidence of the background
            if power[j] <= DIGITAL_SILENCE_POWER:
                st.since_zero = 0
                st.voice_seen = False
                st.pre_voice = 0
            elif st.since_zero < width:
                st.since_zero += 1
            st.n_hist = min(st.n_hist + 1, width)
            evidence = (
                st.since_zero > st.partial_frames and st.n_hist > st.partial_frames and not voiced
            )
            if evidence and not st.voice_seen and st.pre_voice < CONFIRM_FRAMES:
                st.pre_voice += 1
            st.voice_seen = st.voice_seen or voiced
            st.hist[st.hist_pos] = x if evidence else math.inf
            st.hist_pos = (st.hist_pos + 1) % width
            # 2. the noise floor
            floor = st.hist[0]
            for k in range(1, st.n_hist):
                floor = min(floor, st.hist[k])
            clean = st.since_zero < width and st.pre_voice < CONFIRM_FRAMES
            if voiced:
                if clean or not math.isfinite(floor):
                    floor = 0.0
            elif clean and st.voice_seen:  # between voices after digital silence
                floor = 0.0
            elif not math.isfinite(floor):  # no background heard yet: this is it
                floor = x
            floor_db[j] = floor
            # 3. the speech level and the period
            st.level = max(x, st.level - LEVEL_DECAY_DB)
            level_db[j] = st.level
            if st.fixed_power:
                is_low = power[j] < st.power_threshold
                at_floor = False
            else:
                thr = max(floor + VOWEL_OVER_FLOOR_DB, st.level - VOWEL_UNDER_LEVEL_DB)
                is_low = x < thr
                at_floor = (
                    x < floor + SILENCE_OVER_FLOOR_DB or x < st.level - SILENCE_UNDER_LEVEL_DB
                )
            st.low_run = st.low_run + 1 if is_low else 0
            if is_low and (at_floor or st.low_run >= st.voiceless_run):
                per = 2  # Period.VOICELESS
            elif is_low:
                per = 1  # Period.CONSONANT
            else:
                per = 0  # Period.VOWEL
            period[j] = per
            silence[j] = at_floor
            # 4. D4, against the recent vowel peak
            fj = f1[j]
            if st.closure_detect:
                peak = x
                if st.n_recent > 0:
                    peak = st.recent[0]
                    for k in range(1, st.n_recent):
                        peak = max(peak, st.recent[k])
                dip = x < peak - CLOSURE_DIP_DB
                murmur = low_ratio[j] >= CLOSURE_LOW_RATIO and (
                    not math.isfinite(fj) or fj <= CLOSURE_MAX_F1
                )
                closure[j] = at_floor or (dip and murmur)
            if st.n_recent == cap:  # full: the oldest goes
                for k in range(1, cap):
                    st.recent[k - 1] = st.recent[k]
                st.n_recent -= 1
            if not is_low:
                st.recent[st.n_recent] = x
                st.n_recent += 1
            # 5. the pitch votes and Eq. 1
            if per == 0 and voiced:
                if f0[j] >= GENDER_F0_SPLIT_HZ:
                    st.votes_female += 1
                else:
                    st.votes_male += 1
            if st.gender == GENDER_AUTO:
                g = 1 if st.votes_female > st.votes_male else 0
            else:
                g = 1 if st.gender == GENDER_FEMALE else 0
            f2j = f2[j]
            hv = math.nan
            like = (
                VOWEL_F1_HZ[0] <= fj <= VOWEL_F1_HZ[1] and VOWEL_F2_HZ[0] <= f2j <= VOWEL_F2_HZ[1]
            )
            if like:
                d1 = math.log(fj) - st.log_centre[g, 0]
                d2 = math.log(f2j) - st.log_centre[g, 1]
                hv = 0.5 + st.height_scale * (st.rotation_sin * d2 + st.rotation_cos * d1)
            if per == 0 and math.isfinite(hv):
                h = hv
                st.last_vowel = h
            elif per == 2:
                h = st.decay * st.prev
            else:
                h = st.alpha * st.last_vowel
            height[j] = h
            st.prev = h
    return height, closure, silence, period, level_db, floor_db


def track_numpy(states: npt.NDArray[np.void], f: FrameFeatures, counts: IntArray) -> TrackOut:
    """:func:`track` written over arrays: one step per frame index ``j`` for every session
    with a ``j``-th new frame, vectorised over those sessions (numpy).  The same bits as
    :func:`track`; slower at every tick size measured (the module's docstring)."""
    counts = np.asarray(counts, np.int64)
    _check(states, f, counts)
    m = len(f)
    out = TrackOut(
        np.empty(m), np.zeros(m, bool), np.zeros(m, bool), np.empty(m, np.int64), np.empty(m),
        np.empty(m),
    )  # fmt: skip
    first = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    width, cap = FLOOR_WINDOW, RECENT_PEAK_FRAMES
    slots_hist, slots_recent = np.arange(width), np.arange(cap)
    for j in range(int(counts.max(initial=0))):
        s = np.flatnonzero(counts > j)  # the sessions with a j-th frame, and its rows:
        r = first[s] + j
        st = states[s]  # (a copy: written back at the end of the step)
        x = 10.0 * np.log10(f.band_power[r] + 1.0)
        voiced = np.isfinite(f.f0[r])
        # 1. digital silence, and whether this frame is evidence of the background
        zero = f.power[r] <= DIGITAL_SILENCE_POWER
        st["since_zero"] = np.where(zero, 0, np.minimum(st["since_zero"] + 1, width))
        st["voice_seen"] &= ~zero
        st["pre_voice"][zero] = 0
        st["n_hist"] = np.minimum(st["n_hist"] + 1, width)
        partial = st["partial_frames"]
        evidence = (st["since_zero"] > partial) & (st["n_hist"] > partial) & ~voiced
        st["pre_voice"] += evidence & ~st["voice_seen"] & (st["pre_voice"] < CONFIRM_FRAMES)
        st["voice_seen"] |= voiced
        st["hist"][np.arange(s.size), st["hist_pos"]] = np.where(evidence, x, np.inf)
        st["hist_pos"] = (st["hist_pos"] + 1) % width
        # 2. the noise floor
        filled = slots_hist < st["n_hist"][:, None]
        floor = np.where(filled, st["hist"], np.inf).min(axis=1)
        clean = (st["since_zero"] < width) & (st["pre_voice"] < CONFIRM_FRAMES)
        heard = np.isfinite(floor)
        floor = np.where(voiced & (clean | ~heard), 0.0, floor)
        floor = np.where(~voiced & clean & st["voice_seen"], 0.0, floor)
        floor = np.where(~voiced & ~(clean & st["voice_seen"]) & ~heard, x, floor)
        out.floor_db[r] = floor
        # 3. the speech level and the period
        st["level"] = np.maximum(x, st["level"] - LEVEL_DECAY_DB)
        level = st["level"]
        out.level_db[r] = level
        fixed = st["fixed_power"]
        thr = np.maximum(floor + VOWEL_OVER_FLOOR_DB, level - VOWEL_UNDER_LEVEL_DB)
        is_low = np.where(fixed, f.power[r] < st["power_threshold"], x < thr)
        quiet = (x < floor + SILENCE_OVER_FLOOR_DB) | (x < level - SILENCE_UNDER_LEVEL_DB)
        at_floor = ~fixed & quiet
        st["low_run"] = np.where(is_low, st["low_run"] + 1, 0)
        voiceless = is_low & (at_floor | (st["low_run"] >= st["voiceless_run"]))
        per = np.where(
            voiceless, Period.VOICELESS, np.where(is_low, Period.CONSONANT, Period.VOWEL)
        )
        out.period[r] = per
        out.silence[r] = at_floor
        # 4. D4, against the recent vowel peak
        f1 = f.f1[r]
        in_use = slots_recent < st["n_recent"][:, None]
        peak = np.where(in_use, st["recent"], -np.inf).max(axis=1)
        peak = np.where(st["n_recent"] > 0, peak, x)
        dip = x < peak - CLOSURE_DIP_DB
        with np.errstate(invalid="ignore"):
            murmur = (f.low_ratio[r] >= CLOSURE_LOW_RATIO) & (
                ~np.isfinite(f1) | (f1 <= CLOSURE_MAX_F1)
            )
        out.closure[r] = st["closure_detect"] & (at_floor | (dip & murmur))
        full = st["n_recent"] == cap
        st["recent"][full, :-1] = st["recent"][full, 1:]  # full: the oldest goes
        st["n_recent"] -= full
        vowel = ~is_low
        st["recent"][vowel, st["n_recent"][vowel]] = x[vowel]
        st["n_recent"] += vowel
        # 5. the pitch votes and Eq. 1
        votes = (per == Period.VOWEL) & voiced
        with np.errstate(invalid="ignore"):
            st["votes_female"] += votes & (f.f0[r] >= GENDER_F0_SPLIT_HZ)
            st["votes_male"] += votes & (f.f0[r] < GENDER_F0_SPLIT_HZ)
        auto = st["gender"] == GENDER_AUTO
        female = np.where(
            auto, st["votes_female"] > st["votes_male"], st["gender"] == GENDER_FEMALE
        )
        centre = st["log_centre"][np.arange(s.size), female.astype(np.int64)]
        f2 = f.f2[r]
        with np.errstate(invalid="ignore", divide="ignore"):
            like = (f1 >= VOWEL_F1_HZ[0]) & (f1 <= VOWEL_F1_HZ[1])
            like &= (f2 >= VOWEL_F2_HZ[0]) & (f2 <= VOWEL_F2_HZ[1])
            d1 = np.log(f1) - centre[:, 0]
            d2 = np.log(f2) - centre[:, 1]
        rot = st["rotation_sin"] * d2 + st["rotation_cos"] * d1
        hv = np.where(like, 0.5 + st["height_scale"] * rot, np.nan)
        from_vowel = (per == Period.VOWEL) & np.isfinite(hv)
        h = np.where(
            from_vowel,
            hv,
            np.where(
                per == Period.VOICELESS, st["decay"] * st["prev"], st["alpha"] * st["last_vowel"]
            ),
        )
        st["last_vowel"] = np.where(from_vowel, h, st["last_vowel"])
        st["prev"] = h
        out.height[r] = h
        states[s] = st
    return out


class Table:
    """The tracker records of many sessions, kept across ticks: one array of
    :data:`STATE`, a slot per session.

    :meth:`add` gives a session a slot (a freed one first) with its fresh record;
    :meth:`free` gives it back (the record is then left as it was: no tick touches it
    until :meth:`add` hands the slot out again).  A full table grows to twice its size,
    its records copied into a new :attr:`records`: so hold slot indices, never views of
    :attr:`records` across an :meth:`add`.  The server's tick advances the records of
    every session with new frames in one :func:`track_loop` call (``batch.track_many``);
    a session alone has a table of its own with one slot (:class:`LipHeightTracker`).
    """

    def __init__(self, capacity: int = 1) -> None:
        #: ``(capacity,)`` of :data:`STATE`; the slots in use are the sessions' records
        self.records: npt.NDArray[np.void] = np.zeros(max(1, capacity), STATE)
        self._free = list(range(self.records.shape[0] - 1, -1, -1))  # popped lowest first

    def __len__(self) -> int:
        """Slots in use."""
        return int(self.records.shape[0]) - len(self._free)

    def add(self, p: Params) -> int:
        """A slot holding a fresh record for ``p``."""
        if not self._free:
            n = self.records.shape[0]
            grown = np.zeros(2 * n, STATE)
            grown[:n] = self.records
            self.records = grown
            self._free = list(range(2 * n - 1, n - 1, -1))
        slot = self._free.pop()
        self.records[slot] = new_state(p)[0]
        return slot

    def free(self, slot: int) -> None:
        """Give ``slot`` back (its session is closed); it may be handed out again."""
        if not 0 <= slot < self.records.shape[0] or slot in self._free:
            raise ValueError(f"slot={slot!r} is not in use")
        self._free.append(slot)


class LipHeightTracker:
    """One session's tracker: its record (slot :attr:`slot` of :attr:`table`) and
    :func:`track_loop` on it alone.

    ``push(features)`` → :class:`TrackOut` of those frames.  State (all O(1) or bounded,
    one record of :data:`STATE`): the last 2 s of frame power for the noise floor (+inf
    where a frame is no evidence of it), the frames since digital silence and whether a
    voice or a background came first after it, the speech-level tracker, the last vowel
    height, the previous height, the length of the current low-power run, pitch votes
    for gender=auto.

    ``table``: where the record lives (None: a table of its own, one slot).  A server
    moves it into the table its ticks advance (:meth:`move_to`, once); :meth:`close`
    (``Session.flush``), or the tracker being dropped, frees the slot.
    """

    def __init__(self, p: Params, table: Table | None = None) -> None:
        self.p = p
        self.table = Table(1) if table is None else table
        self.slot = self.table.add(p)
        self._close = weakref.finalize(self, self.table.free, self.slot)
        self._close.atexit = False
        self._slots = np.array([self.slot], np.int64)
        self._start = np.zeros(1, np.int64)
        self._count = np.zeros(1, np.int64)

    @property
    def state(self) -> npt.NDArray[np.void]:
        """``(1,)`` of :data:`STATE`: the record (a view, until its table grows)."""
        return self.table.records[self.slot : self.slot + 1]

    @property
    def closed(self) -> bool:
        return not self._close.alive

    @property
    def gender(self) -> str:
        if self.closed:
            raise ValueError("gender after close()")
        return gender_of(self.table.records[self.slot])

    def move_to(self, table: Table) -> None:
        """Carry the record over to a slot of ``table`` (the old slot is freed)."""
        if self.closed:
            raise ValueError("move_to() after close()")
        slot = table.add(self.p)
        table.records[slot] = self.table.records[self.slot]
        self._close()
        self.table, self.slot = table, slot
        self._close = weakref.finalize(self, table.free, slot)
        self._close.atexit = False
        self._slots[0] = slot

    def close(self) -> None:
        """Free the slot (once; the tracker can push no more)."""
        self._close()
        self.slot = -1  # (track_loop refuses it)
        self._slots[0] = -1

    def push(self, f: FrameFeatures) -> TrackOut:
        """Raw heights, closure/silence flags, periods, level and floor of these frames."""
        self._count[0] = len(f)
        return loop_rows(self.table.records, self._slots, self._start, self._count, f)
