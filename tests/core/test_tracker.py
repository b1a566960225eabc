"""The tracker stage (``core/tracker.py``): its compiled loop and its numpy form give the
same bits, for many sessions batched in one call, and equal the plain Python tracker the
compiled recursion first replaced; a batch gives each session what it gets alone."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest

from lipstream.core import formants, tracker
from lipstream.core.formants import FrameFeatures
from lipstream.core.lipheight import height_from_formants, power_db, vowel_like
from lipstream.core.params import Params, make_params
from lipstream.core.pcm import Framer
from lipstream.core.tracker import (
    CLOSURE_DIP_DB,
    CLOSURE_LOW_RATIO,
    CLOSURE_MAX_F1,
    CONFIRM_FRAMES,
    DIGITAL_SILENCE_POWER,
    FLOOR_WINDOW,
    GENDER_F0_SPLIT_HZ,
    LEVEL_DECAY_DB,
    PARTIAL_FRAMES,
    RECENT_PEAK_FRAMES,
    SILENCE_OVER_FLOOR_DB,
    SILENCE_UNDER_LEVEL_DB,
    VOICELESS_FRAMES,
    VOWEL_OVER_FLOOR_DB,
    VOWEL_UNDER_LEVEL_DB,
    LipHeightTracker,
    Period,
    TrackOut,
)

FloatArray = npt.NDArray[np.float64]


# The tracker as it was before its recursion was compiled, kept as the reference; its
# noise floor (D2: measured on the background only).
class ReferenceTracker:
    """Causal §3.1 at 100 Hz with D2 and D4.  ``push(features)`` → per-frame arrays.

    State (all O(1) or bounded): the last 2 s of frame power for the noise floor,
    the speech-level tracker, the last vowel height, the previous height, the length
    of the current low-power run, pitch votes for gender=auto.
    """

    def __init__(self, p: Params) -> None:
        self.p = p
        # dB of the last FLOOR_WINDOW frames where they are background, +inf elsewhere
        self._hist_db: FloatArray = np.zeros(0)
        self._frames = 0  # frames so far (only whether it exceeds PARTIAL_FRAMES matters)
        self._since_zero = FLOOR_WINDOW  # frames since digital silence, up to FLOOR_WINDOW
        self._voice_seen = False  # a voiced frame since digital silence
        self._pre_voice = 0  # background frames before it, up to CONFIRM_FRAMES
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
        if m == 0:
            return per, closure, silence, levels, np.zeros(0)
        voiced = np.isfinite(f.f0)
        # Background: unvoiced frames whose window is all sound (not digital silence,
        # nor within PARTIAL_FRAMES of it or of the stream start).
        # Digital silence is the floor while it is within FLOOR_WINDOW and no background
        # was confirmed (CONFIRM_FRAMES of it heard before any voice) since it.
        clean = np.zeros(m, dtype=bool)
        voice_seen = np.zeros(m, dtype=bool)
        background = np.zeros(m, dtype=bool)
        for j, silent in enumerate((f.power <= DIGITAL_SILENCE_POWER).tolist()):
            if silent:
                self._since_zero, self._voice_seen, self._pre_voice = 0, False, 0
            else:
                self._since_zero = min(self._since_zero + 1, FLOOR_WINDOW)
            self._frames += 1
            background[j] = (
                self._since_zero > PARTIAL_FRAMES
                and self._frames > PARTIAL_FRAMES
                and not voiced[j]
            )
            if background[j] and not self._voice_seen:
                self._pre_voice = min(self._pre_voice + 1, CONFIRM_FRAMES)
            self._voice_seen = self._voice_seen or bool(voiced[j])
            voice_seen[j] = self._voice_seen
            clean[j] = self._since_zero < FLOOR_WINDOW and self._pre_voice < CONFIRM_FRAMES
        hist = np.concatenate([self._hist_db, np.where(background, db, np.inf)])
        nh = self._hist_db.size
        padded = np.concatenate([np.full(FLOOR_WINDOW - 1, np.inf), hist])
        windows = np.lib.stride_tricks.sliding_window_view(padded, FLOOR_WINDOW)
        floors = windows[nh : nh + m].min(axis=1)
        # A voiced frame's floor is 0 dB (digital silence) while it is clean or no
        # background has been heard; so is an unvoiced one's while it is clean after a
        # voice; an unvoiced frame with no background heard is its own floor.
        zero = (voiced & (clean | ~np.isfinite(floors))) | (~voiced & clean & voice_seen)
        floors = np.where(zero, 0.0, floors)
        floors = np.where(np.isfinite(floors), floors, db)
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


#: numpy's log and log10 here are the C library's, as the compiled loop's ``math.log`` and
#: ``math.log10`` are: then the two forms agree to the bit. (numpy's own SIMD logarithms,
#: on AVX-512 machines, may differ in the last bit: there to 1e-12.)
_X = np.geomspace(1e-3, 1e9, 4001)
EXACT = bool(
    (np.log(_X) == np.array([math.log(v) for v in _X.tolist()])).all()
    and (np.log10(_X) == np.array([math.log10(v) for v in _X.tolist()])).all()
)


def _assert_same(got: TrackOut, want: TrackOut, exact: bool, what: str) -> None:
    for name in TrackOut.__slots__:
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype and a.shape == b.shape, (what, name)
        if a.dtype.kind == "f" and not exact:
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, err_msg=f"{what}: {name}")
        else:
            np.testing.assert_array_equal(a, b, err_msg=f"{what}: {name}")


def _concat(parts: list[TrackOut]) -> TrackOut:
    return TrackOut(*(np.concatenate([getattr(p, n) for p in parts]) for n in TrackOut.__slots__))


def _features(x: np.ndarray, sr: int) -> FrameFeatures:
    p = make_params(sample_rate=sr)
    fr = Framer(sr)
    w = np.concatenate([fr.push(x), fr.flush()])
    return formants.analyse(w, sr, p.lpc_cutoff_hz, p.lpc_order)


def _mixed(x0: np.ndarray, sr0: int) -> np.ndarray:
    """Digital silence, noise after it and speech after that, and speech right after
    digital silence (the floor's cases)."""
    noise = np.random.default_rng(5).normal(size=sr0 // 2) * 0.003
    silent = np.zeros(sr0 // 4)
    return np.concatenate(
        [silent, noise, silent[:800], noise, x0[: sr0 // 2], silent, x0, silent[:800], x0]
    )


@pytest.mark.parametrize(
    "settings",
    [
        {},
        {"gender": "female"},
        {"gender": "male", "closure_detect": False},
        {"power": "fixed"},
        {"alpha": 0.3, "decay": 0.8},
    ],
)
def test_the_tracker_equals_the_python_one(
    natural_speech: tuple[np.ndarray, int], speech: tuple[np.ndarray, int], settings: dict
) -> None:
    x0, sr0 = natural_speech
    parts = [_features(*natural_speech), _features(*speech), _features(_mixed(x0, sr0), sr0)]
    feats = FrameFeatures.concat(parts)
    p = make_params(sample_rate=16000, **settings)
    new, ref = LipHeightTracker(p), ReferenceTracker(p)
    rng = np.random.default_rng(3)
    start = 0
    while start < len(feats):
        n = int(rng.integers(0, 40))
        part = feats.rows(start, start + n)
        _assert_same(new.push(part), ref.push(part), False, f"frames {start}..")
        assert new.gender == ref.gender
        start += n
    assert len(feats) > 400
    assert np.isfinite(feats.f1[::3]).any()


@pytest.fixture(scope="module")
def sessions(
    natural_speech: tuple[np.ndarray, int],
    speech: tuple[np.ndarray, int],
    female_speech: tuple[np.ndarray, int],
) -> list[tuple[FrameFeatures, Params]]:
    """Streams of different audio, rates and settings: (features, params) each."""
    from scipy.signal import resample_poly

    x0, sr0 = natural_speech
    xs, srs = speech
    xf, srf = female_speech
    return [
        (_features(x0, sr0), make_params(sample_rate=sr0)),
        (_features(xs, srs), make_params(sample_rate=srs, gender="male")),
        (_features(xf, srf), make_params(sample_rate=srf)),  # auto: votes female
        (_features(xf, srf), make_params(sample_rate=srf, gender="female", alpha=0.3)),
        (_features(_mixed(x0, sr0), sr0), make_params(sample_rate=sr0)),
        (_features(_mixed(x0, sr0), sr0), make_params(sample_rate=sr0, power="fixed")),
        (_features(resample_poly(x0, 1, 2), 8000), make_params(sample_rate=8000)),
        (
            _features(resample_poly(xs[::-1], 48000, srs), 48000),
            make_params(sample_rate=48000, closure_detect=False, decay=0.8),
        ),
        (_features(np.zeros(0), sr0), make_params(sample_rate=sr0)),  # no frames at all
    ]


def test_one_call_for_many_sessions_equals_each_alone(
    sessions: list[tuple[FrameFeatures, Params]],
) -> None:
    """Many sessions through one call a tick, each with its own chunking (none new in
    some ticks): every session's outputs are those it gets alone, whole, and those of the
    plain Python tracker; the numpy form gives the compiled loop's bits and records."""
    n = len(sessions)
    states = np.concatenate([tracker.new_state(p) for _, p in sessions])
    spec_states = states.copy()
    done = np.zeros(n, np.int64)
    got: list[list[TrackOut]] = [[] for _ in sessions]
    rng = np.random.default_rng(7)
    ticks = 0
    while any(done[k] < len(f) for k, (f, _) in enumerate(sessions)):
        left = np.array([len(f) for f, _ in sessions]) - done
        # 0 frames for a third of the sessions in a tick, else up to 30 (a 300 ms chunk)
        want = np.where(rng.random(n) < 0.33, 0, rng.integers(1, 31, n))
        counts = np.minimum(want, left).astype(np.int64)
        parts = [
            f.rows(int(done[k]), int(done[k] + counts[k])) for k, (f, _) in enumerate(sessions)
        ]
        stacked = FrameFeatures.concat(parts)
        out = tracker.track(states, stacked, counts)
        out_spec = tracker.track_numpy(spec_states, stacked, counts)
        assert len(out) == len(out_spec) == int(counts.sum())
        _assert_same(out_spec, out, EXACT, f"tick {ticks}")
        if EXACT:
            assert spec_states.tobytes() == states.tobytes(), f"tick {ticks}"
        start = 0
        for k in range(n):
            got[k].append(out.rows(start, start + int(counts[k])))
            start += int(counts[k])
        done += counts
        ticks += 1
    assert ticks > 50
    for k, (f, p) in enumerate(sessions):
        alone = LipHeightTracker(p)
        whole = alone.push(f)
        _assert_same(_concat(got[k]), whole, True, f"session {k}")
        assert tracker.gender_of(states[k]) == alone.gender
        assert states[k].tobytes() == alone.state[0].tobytes()
        _assert_same(_concat(got[k]), ReferenceTracker(p).push(f), False, f"reference {k}")
    genders = [tracker.gender_of(s) for s in states]
    assert genders[:4] == ["male", "male", "female", "female"], genders
    assert sum(len(f) for f, _ in sessions) > 2000


def test_track_many_advances_each_session_in_the_table(
    sessions: list[tuple[FrameFeatures, Params]],
) -> None:
    """``batch.track_many`` advances the sessions' records in one table in one call, on
    the features stacked as the analysis made them: a session may have no new frames, a
    session without a tracker (None) gets no rows, and a tracker whose record is in a
    table of its own moves into the batch's table on its first tick, once."""
    from lipstream.core.batch import Stack, track_many

    table = tracker.Table()
    trackers = [LipHeightTracker(p, table if k % 2 else None) for k, (_, p) in enumerate(sessions)]
    alone = [LipHeightTracker(p) for _, p in sessions]
    for lo, hi in ((0, 7), (7, 7), (7, 60), (60, 61), (61, 10**6)):
        parts = [f.rows(lo, hi) if k % 3 else f.rows(lo, lo) for k, (f, _) in enumerate(sessions)]
        parts.append(sessions[0][0].rows(lo, hi))  # a session that tracks nothing
        # stacked in another order than the sessions': the rows of each are its offsets
        order = list(range(len(parts)))[::-1]
        starts, counts, base = [0] * len(parts), [len(f) for f in parts], 0
        for k in order:
            starts[k], base = base, base + counts[k]
        stack = Stack(FrameFeatures.concat([parts[k] for k in order]), starts, counts)
        out = track_many(table, [*trackers, None], stack)
        assert out is not None and len(out) == len(stack.features)
        assert all(t.table is table for t in trackers)
        for k, part in enumerate(parts[:-1]):
            got = out.rows(starts[k], starts[k] + counts[k])
            _assert_same(got, alone[k].push(part), True, f"session {k}, frames {lo}..{hi}")
    assert len(table) == len(trackers) and len({t.slot for t in trackers}) == len(trackers)
    for t, a in zip(trackers, alone, strict=True):
        assert t.state.tobytes() == a.state.tobytes() and t.gender == a.gender
    assert track_many(table, [None], Stack(sessions[0][0].rows(0, 3), [0], [3])) is None


def test_table_reuses_freed_slots_and_grows_under_live_sessions(
    sessions: list[tuple[FrameFeatures, Params]],
) -> None:
    """Slots come back when their sessions close (or are dropped) and are handed out
    again with a fresh record; a full table grows without disturbing the sessions in it
    (they hold slots, not views); a closed session's slot is never touched by later
    ticks until it is handed out again, and its tracker refuses to push."""
    import gc

    from lipstream.core.batch import Stack, track_many

    f, p = sessions[0]
    table = tracker.Table(2)
    live = [LipHeightTracker(p, table), LipHeightTracker(p, table)]
    alone = [LipHeightTracker(p), LipHeightTracker(p)]
    for t, a in zip(live, alone, strict=True):
        t.push(f.rows(0, 40))
        a.push(f.rows(0, 40))
    first = table.records
    grow = [LipHeightTracker(q, table) for _, q in sessions]  # 2 → 16 slots, copied
    assert table.records is not first and table.records.shape[0] >= len(live) + len(grow)
    for t, a in zip(live, alone, strict=True):
        assert t.state.tobytes() == a.state.tobytes()
    closed = grow.pop(0)
    slot = closed.slot
    closed.close()
    closed.close()  # once
    assert closed.closed and closed.slot == -1 and len(table) == len(live) + len(grow)
    with pytest.raises(ValueError, match="slots"):
        closed.push(f.rows(40, 50))
    before = table.records[slot].tobytes()
    everyone = live + grow
    assert len(f) >= 120
    for tick, lo in enumerate(range(40, len(f) - 20, 20)):
        n = [20 if (k + tick) % 3 else 0 for k in range(len(everyone))]  # some idle
        stack = Stack(FrameFeatures.concat([f.rows(lo, lo + m) for m in n]), [0] * len(n), n)
        stack.starts[:] = np.concatenate([[0], np.cumsum(n)[:-1]]).tolist()
        track_many(table, everyone, stack)
        for k, (t, a) in enumerate(zip(live, alone, strict=True)):
            if n[k]:
                a.push(f.rows(lo, lo + 20))
            assert t.state.tobytes() == a.state.tobytes()
        assert table.records[slot].tobytes() == before
    again = LipHeightTracker(p, table)
    assert again.slot == slot  # reused, with a fresh record
    assert again.state.tobytes() == tracker.new_state(p).tobytes()
    dropped = grow.pop().slot
    everyone.pop()
    gc.collect()  # a tracker dropped without close() frees its slot too
    assert LipHeightTracker(p, table).slot == dropped
    with pytest.raises(ValueError, match="not in use"):
        table.free(slot + 10**6)


def test_track_refuses_inconsistent_inputs(sessions: list[tuple[FrameFeatures, Params]]) -> None:
    f, p = sessions[0]
    states = np.concatenate([tracker.new_state(p), tracker.new_state(p)])
    for counts in ([5, 4], [5], [-1, 11], [10, 1], [5, 5, 0]):
        for fn in (tracker.track, tracker.track_numpy):
            with pytest.raises(ValueError, match="counts"):
                fn(states, f.rows(0, 10), np.array(counts, np.int64))
    i = np.arange(2, dtype=np.int64)
    with pytest.raises(ValueError, match="counts"):  # one F0 short
        tracker.track_loop(states, i, i * 5, i * 0 + 5, *[np.ones(10)] * 5, np.ones(9))
    for slots, starts, counts in (([0, 2], [0, 5], [5, 5]), ([0, 1], [0, 6], [5, 5])):
        with pytest.raises(ValueError, match="slots"):  # no such slot; past the frames
            tracker.track_loop(
                states, *(np.array(v, np.int64) for v in (slots, starts, counts)),
                *[np.ones(10)] * 6,
            )  # fmt: skip
    with pytest.raises(ValueError, match="STATE"):
        tracker.track(np.zeros(2), f.rows(0, 10), np.array([5, 5], np.int64))
