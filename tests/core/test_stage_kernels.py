"""The compiled per-frame stages equal the plain Python ones they replaced, on real audio.

``ReferenceEltStage`` is ``lipheight.EltStage`` as it was before ``kernels.elt_push``
(lists per field, one frame at a time) and ``ReferenceLevelFilter`` the ``keys="levels"``
rule of ``streaming.LimitedFilter`` before ``kernels.level_keys``, kept here as the
references: the compiled stages must give the same frames, field for field and bit for
bit, for any chunking, fps, smoothing and look-ahead.
"""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from lipstream.core import formants, kernels, lipheight
from lipstream.core.formants import FrameFeatures
from lipstream.core.labial import SUBFRAMES, LabialStage, subframes
from lipstream.core.labial import default_model as default_labial_model
from lipstream.core.lipheight import EltFrame, Period, TrackOut, decimate_index, power_db
from lipstream.core.params import OFFLINE, Lookahead, Params, make_params, scale_frames
from lipstream.core.pcm import Framer
from lipstream.core.session import output_frames
from lipstream.core.streaming import (
    ABS_FLOOR_DBFS,
    CLOSE_REL_DB,
    DIP_SPREAD_DB,
    FULL_SCALE_SINE_DB,
    HISTORY_S,
    OPEN_HYSTERESIS,
    PAUSE_OVER_FLOOR_DB,
    PAUSE_REL_DB,
    PRIOR_HI,
    PRIOR_LO,
    LimitedFilter,
)


class ReferenceEltStage:
    """Smoothing (centred, ``smoothing`` frames) and decimation to ``fps``, causal; each
    output frame also read ``d`` = 1 .. ``subframes`` 100 Hz frames earlier
    (:attr:`sub`: the sub-frames of the frames the last push returned)."""

    def __init__(self, p: Params, subframes: int = 0) -> None:
        self.p = p
        self.half = p.smoothing // 2
        self.a = 100 // (2 * p.fps)
        self.reach = max(self.half, self.a)
        self.subframes = subframes
        self.sub: list[list[EltFrame]] = []
        self.next_out = 0
        self._base = 0
        self._cols: dict[str, list[Any]] = {name: [] for name in _COLUMNS}
        self._bands: list[npt.NDArray[np.float64]] = []
        self._n = 0

    def push(
        self, tr: TrackOut, f: FrameFeatures, final_total: int | None = None
    ) -> list[EltFrame]:
        cols = self._cols
        for name, values in (
            ("h", tr.height),
            ("cl", tr.closure),
            ("si", tr.silence),
            ("per", tr.period),
            ("lev", tr.level_db),
            ("flo", tr.floor_db),
            ("f1", f.f1),
            ("f2", f.f2),
            ("db", power_db(f.band_power)),
            ("lr", f.low_ratio),
            ("hr", f.high_ratio),
            ("f0", f.f0),
            ("vo", f.voicing),
        ):
            cols[name].extend(values.tolist())
        self._bands.extend(f.bands)
        self._n += len(tr.height)
        out: list[EltFrame] = []
        self.sub = []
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
            self.sub.append([self._frame(i, max(0, j - d)) for d in range(1, self.subframes + 1)])
            self.next_out += 1
        self._trim()
        return out

    def _frame(self, i: int, j: int) -> EltFrame:
        b = self._base
        c = self._cols
        lo = max(0, j - self.half) - b
        hi = min(self._n, j + self.half + 1) - b
        hs = c["h"][lo:hi]
        height = sum(hs) / len(hs) if len(hs) < 8 else float(np.mean(hs))
        clo = max(0, j - self.a) - b
        chi = min(self._n, j + self.a + 1) - b
        k = j - b
        return EltFrame(
            index=i,
            height=height,
            closure=any(c["cl"][clo:chi]),
            silence=all(c["si"][clo:chi]),
            period=c["per"][k],
            f1=c["f1"][k],
            f2=c["f2"][k],
            power_db=c["db"][k],
            low_ratio=c["lr"][k],
            high_ratio=c["hr"][k],
            f0=c["f0"][k],
            voicing=c["vo"][k],
            level_db=c["lev"][k],
            floor_db=c["flo"][k],
            bands=self._bands[k].astype(np.float32),
        )

    def _trim(self) -> None:
        j_next = decimate_index(self.next_out, self.p.fps)
        keep_from = max(0, j_next - self.subframes - self.reach)
        drop = keep_from - self._base
        if drop > 0:
            for col in self._cols.values():
                del col[:drop]
            del self._bands[:drop]
            self._base = keep_from


_COLUMNS = ("h", "cl", "si", "per", "lev", "flo", "f1", "f2", "db", "lr", "hr", "f0", "vo")


def same_frame(a: EltFrame, b: EltFrame) -> bool:
    """Field for field, bit for bit (NaN equals NaN), with the same Python types."""
    for fl in fields(EltFrame):
        x, y = getattr(a, fl.name), getattr(b, fl.name)
        if fl.name == "bands":
            if x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
                return False
        elif type(x) is not type(y) or repr(x) != repr(y):
            return False
    return True


def chunk_sizes(n: int, how: str, rng: np.random.Generator) -> list[int]:
    if how == "whole":
        return [n]
    if how == "random":
        sizes = []
        while sum(sizes) < n:
            sizes.append(int(rng.integers(1, 4000)))
        return sizes
    step = {"10ms": 160, "100ms": 1600, "1-sample-ish": 37}[how]
    return [step] * (n // step + 1)


def run_elt(
    stage_cls: Any,
    x: np.ndarray,
    sr: int,
    p: Params,
    sizes: list[int],
    subframes: int = 0,
    subs: list[tuple[np.ndarray, np.ndarray]] | None = None,
) -> list[EltFrame]:
    """Framer → analysis → tracker → ``stage_cls(p, subframes)``, fed in chunks of
    ``sizes``; each frame's sub-frames' fields and bands appended to ``subs``."""
    framer, tracker, elt = Framer(sr), lipheight.LipHeightTracker(p), stage_cls(p, subframes)
    out: list[EltFrame] = []

    def feed(w: np.ndarray, final: bool) -> None:
        feats = formants.analyse(w, sr, p.lpc_cutoff_hz, p.lpc_order)
        n_out = output_frames(framer.total, sr, p.fps) if final else None
        frames = elt.push(tracker.push(feats), feats, final_total=n_out)
        out.extend(frames)
        if subs is None:
            return
        if isinstance(elt, ReferenceEltStage):
            for fs in elt.sub:
                subs.append((lipheight.elt_fields(fs), np.array([f.bands for f in fs], np.float32)))
        else:
            assert elt.sub_fields.shape == (len(frames), subframes, kernels.ELT_FIELDS)
            subs.extend(zip(elt.sub_fields, elt.sub_bands, strict=True))

    pos = 0
    for s in sizes:
        if pos >= x.size:
            break
        feed(framer.push(x[pos : pos + s]), False)
        pos += s
    feed(framer.flush(), True)
    return out


@pytest.mark.parametrize("fps", [12, 24, 60])
@pytest.mark.parametrize("how", ["whole", "10ms", "100ms", "random"])
def test_elt_stage_equals_python(
    natural_speech: tuple[np.ndarray, int], speech: tuple[np.ndarray, int], fps: int, how: str
) -> None:
    rng = np.random.default_rng(fps)
    for x, sr in (natural_speech, speech):
        x = np.concatenate([x, np.zeros(sr // 2, x.dtype), x])  # a pause: silence flags
        p = make_params(sample_rate=sr, fps=fps)
        sizes = chunk_sizes(x.size, how, rng)
        got = run_elt(lipheight.EltStage, x, sr, p, sizes)
        ref = run_elt(ReferenceEltStage, x, sr, p, sizes)
        assert len(got) == len(ref) == output_frames(x.size, sr, fps)
        bad = [i for i, (a, b) in enumerate(zip(got, ref, strict=True)) if not same_frame(a, b)]
        assert not bad, f"frames differ from the Python stage at {bad[:5]} (fps {fps}, {how})"
        assert any(f.closure for f in got) and any(f.silence for f in got)


@pytest.mark.parametrize("fps", [12, 24, 60])
@pytest.mark.parametrize("how", ["whole", "10ms", "random"])
def test_elt_sub_frames_equal_python(
    natural_speech: tuple[np.ndarray, int], fps: int, how: str
) -> None:
    """Each frame's sub-frames (D11's, 10 .. 30 ms earlier) are the Python stage's, bit for
    bit, and the main frames are unchanged by them."""
    x, sr = natural_speech
    p = make_params(sample_rate=sr, fps=fps)
    sizes = chunk_sizes(x.size, how, np.random.default_rng(fps))
    got_sub: list[tuple[np.ndarray, np.ndarray]] = []
    ref_sub: list[tuple[np.ndarray, np.ndarray]] = []
    got = run_elt(lipheight.EltStage, x, sr, p, sizes, SUBFRAMES, got_sub)
    ref = run_elt(ReferenceEltStage, x, sr, p, sizes, SUBFRAMES, ref_sub)
    plain = run_elt(lipheight.EltStage, x, sr, p, sizes)
    assert all(same_frame(a, b) for a, b in zip(got, plain, strict=True))
    assert all(same_frame(a, b) for a, b in zip(got, ref, strict=True))
    assert len(got_sub) == len(ref_sub) == len(got)
    for i, ((gf, gb), (rf, rb)) in enumerate(zip(got_sub, ref_sub, strict=True)):
        assert gf.tobytes() == rf.tobytes() and gb.tobytes() == rb.tobytes(), (i, fps, how)
    # the sub-frames are other frames: frame i's first is not frame i itself
    assert any(
        gf[0].tobytes() != lipheight.elt_fields([f]).tobytes()
        for (gf, _), f in zip(got_sub, got, strict=True)
    )


@pytest.mark.parametrize("smoothing", [1, 3, 9, 15])
def test_elt_stage_equals_python_for_any_smoothing(
    natural_speech: tuple[np.ndarray, int], smoothing: int
) -> None:
    """Windows of 8 or more frames take numpy's 8-way summation (np.mean's floats)."""
    x, sr = natural_speech
    p = make_params(sample_rate=sr, smoothing=smoothing)
    sizes = chunk_sizes(x.size, "100ms", np.random.default_rng(0))
    got = run_elt(lipheight.EltStage, x, sr, p, sizes)
    ref = run_elt(ReferenceEltStage, x, sr, p, sizes)
    assert all(same_frame(a, b) for a, b in zip(got, ref, strict=True))
    assert len(got) == len(ref)


def test_numpy_summation_order() -> None:
    """The compiled sum is numpy's, bit for bit, for every window length it serves
    (values of very different magnitudes, so that another order would round otherwise)."""
    rng = np.random.default_rng(1)
    a = rng.standard_normal(400) * 10.0 ** rng.integers(-8, 8, 400)
    for n in range(1, kernels.PAIRWISE_BLOCK + 1):
        for lo in range(0, 200, 7):
            got = kernels._numpy_sum(a, lo, lo + n)
            assert got == float(np.sum(a[lo : lo + n])), (n, lo)
            if n < 8:
                assert got == sum(a[lo : lo + n].tolist())
    # and a different order does round otherwise on these values (the test can fail)
    assert any(sum(a[lo : lo + 9].tolist()) != float(np.sum(a[lo : lo + 9])) for lo in range(200))


def test_elt_push_checks_its_inputs() -> None:
    one, yes, per = np.ones(4), np.ones(4, np.bool_), np.ones(4, np.int64)
    bands = np.ones((4, 2))
    params = np.array([24, 100, 2, 2, 2], np.int64)

    def push(buf_cap: int = 8, prm: np.ndarray = params, **kw: Any) -> None:
        cols = [kw.get(name, one) for name in ("f1", "f2", "db", "lr", "hr", "f0", "vo", "lev")]
        kernels.elt_push(
            np.zeros((kernels.ELT_FIELDS, buf_cap)),
            np.zeros((buf_cap, 2), np.float32),
            np.zeros(kernels.ELT_STATE, np.int64),
            prm,
            -1,
            one,
            yes,
            yes,
            per,
            *cols,
            kw.get("flo", one),
            kw.get("bands", bands),
        )

    push()  # consistent
    with pytest.raises(ValueError, match="inconsistent"):
        push(buf_cap=3)  # no room for the frames
    with pytest.raises(ValueError, match="inconsistent"):
        push(f0=one[:3])
    with pytest.raises(ValueError, match="inconsistent"):
        push(bands=np.ones((4, 3)))  # bands wider than the buffer's
    with pytest.raises(ValueError, match="inconsistent"):
        push(prm=np.array([24, 100, 100, 2, 100], np.int64))  # window > 128 frames


class ReferenceLevelFilter:
    """``LimitedFilter`` with ``keys="levels"`` as it was before ``kernels.level_keys``
    (one frame at a time, in Python): the reference; with D11's sub-frames (each phase
    a ``LabialStage`` and a run of its own)."""

    def __init__(self, p: Params, lookahead: Lookahead) -> None:
        self.p = p
        self.L = lookahead
        self.history = max(scale_frames(p.disk, p.fps) * 2, round(HISTORY_S * p.fps))
        self.frames: list[EltFrame] = []
        self.base = 0
        self.lo = PRIOR_LO
        self.hi = PRIOR_HI
        self.next_t = 0
        self.out: list[int] = []
        self._floor_db = FULL_SCALE_SINE_DB + ABS_FLOOR_DBFS
        self._prev_dip = False
        self._labial_run = False
        # D11: the lip-closure probability of each frame, by index
        self._labial = LabialStage(default_labial_model(), lookahead, p.fps)
        self._p: dict[int, float] = {}
        n_sub = subframes(p)
        self._sub_stages = [
            LabialStage(default_labial_model(), lookahead, p.fps) for _ in range(n_sub)
        ]
        self._sub_p: list[dict[int, float]] = [{} for _ in range(n_sub)]
        self._sub_run = [False] * n_sub
        self._sub: dict[int, list[EltFrame]] = {}

    def _n(self) -> int:
        return self.base + len(self.frames)

    def _norm(self, k: int) -> float:
        return (self.frames[k - self.base].height - self.lo) / max(self.hi - self.lo, 1e-9)

    def _below_floor(self, f: EltFrame) -> bool:
        return not f.power_db >= self._floor_db

    def _level_key(self, t: int) -> int:
        f = self.frames[t - self.base]
        n = self._n()

        def db(k: int) -> float:
            return self.frames[min(max(k, self.base), n - 1) - self.base].power_db

        nxt = t if self.L == 0 else t + 1
        rel = f.power_db - f.level_db
        dip = f.closure and f.power_db <= min(db(t - 1), db(t - 2), db(nxt))
        closed = (
            dip
            or (f.closure and rel <= CLOSE_REL_DB)
            or (f.closure and self._prev_dip and f.power_db - db(t - 1) <= DIP_SPREAD_DB)
        )
        self._prev_dip = dip
        model = self._labial.model
        p_here = self._p.get(t, math.nan)
        if closed and p_here < model.reopen:
            closed = False  # a closure the lips do not make
        if not p_here >= model.on:
            self._labial_run = False  # the run of likely closed lips is over
        elif (
            not self._labial_run
            and not f.silence
            and f.low_ratio >= model.low_min
            and self._norm(t) < self.p.open_level
        ):
            closed = True  # a murmur: the run's first frame low in energy and not open
            self._labial_run = True
        for d, sf in enumerate(self._sub.get(t, [])):  # the same on each sub-frame
            p_sub = self._sub_p[d].get(t, math.nan)
            if not p_sub >= model.on:
                self._sub_run[d] = False
            elif (
                not self._sub_run[d]
                and not sf.silence
                and sf.low_ratio >= model.low_min
                and (sf.height - self.lo) / max(self.hi - self.lo, 1e-9) < self.p.open_level
                and self._norm(t) < self.p.open_level
            ):
                closed = True
                self._sub_run[d] = True
        pause = (
            f.silence
            or f.period == Period.VOICELESS
            or rel <= PAUSE_REL_DB
            or f.power_db - f.floor_db <= PAUSE_OVER_FLOOR_DB
            or self._below_floor(f)
        )
        if pause or closed:
            return 0
        prev = self.out[-1] if self.out else 0

        def opens(x: float, was_open: bool) -> bool:
            h = -OPEN_HYSTERESIS if was_open else OPEN_HYSTERESIS
            return x >= self.p.open_level + h

        v = 2 if opens(self._norm(t), prev == 2) else 1
        if self.L != 0 and prev in (1, 2) and v != prev and t + 1 < n:
            v_next = 2 if opens(self._norm(t + 1), v == 2) else 1
            if v_next != v:
                v = prev
        return v

    def _probabilities(self, final: bool) -> None:
        for stage, probs in (
            (self._labial, self._p),
            *zip(self._sub_stages, self._sub_p, strict=True),
        ):
            start = stage.next
            for k, v in enumerate(stage.probabilities(self._n() - 1, final).tolist()):
                probs[start + k] = v

    def push(
        self, f: EltFrame, sub: list[EltFrame] | None = None
    ) -> list[tuple[EltFrame, int, float]]:
        self.frames.append(f)
        self._labial.push(lipheight.elt_fields([f]), np.asarray(f.bands, np.float64)[None, :])
        for d, stage in enumerate(self._sub_stages):
            if sub is None:  # none given: a frame without bands, no probability
                stage.push(np.full((1, kernels.ELT_FIELDS), np.nan), np.zeros((1, 0)))
            else:
                stage.push(
                    lipheight.elt_fields([sub[d]]), np.asarray(sub[d].bands, np.float64)[None, :]
                )
        if sub:
            self._sub[f.index] = sub
        self._probabilities(final=False)
        if math.isfinite(f.height) and not self._below_floor(f):
            self.lo = min(self.lo, f.height)
            self.hi = max(self.hi, f.height)
        out = []
        if self.L is not OFFLINE:
            while self.next_t + self.L < self._n():
                out.append(self._emit())
        if self.L is not OFFLINE and self.next_t - self.history > self.base:
            keep = self.next_t - self.history
            del self.frames[: keep - self.base]
            self.base = keep
        return out

    def flush(self) -> list[tuple[EltFrame, int, float]]:
        self._probabilities(final=True)
        out = []
        while self.next_t < self._n():
            out.append(self._emit())
        return out

    def _emit(self) -> tuple[EltFrame, int, float]:
        t = self.next_t
        key = self._level_key(t)
        self.out.append(key)
        self.next_t += 1
        f = self.frames[t - self.base]
        lip = min(1.0, max(0.0, (f.height - self.lo) / max(self.hi - self.lo, 1e-9)))
        if self._below_floor(f):
            lip = 0.0
        return f, key, lip


Push = tuple[list[EltFrame], np.ndarray, np.ndarray, np.ndarray]


def elt_pushes(x: np.ndarray, sr: int, p: Params, sizes: list[int]) -> list[Push]:
    """The ELT frames, their fields and their sub-frames' fields and bands of each push
    (the last: the flush), as a Session makes them."""
    framer, tracker = Framer(sr), lipheight.LipHeightTracker(p)
    elt = lipheight.EltStage(p, subframes(p))
    pushes = []
    pos = 0

    def push(w: np.ndarray, n_out: int | None) -> None:
        feats = formants.analyse(w, sr, p.lpc_cutoff_hz, p.lpc_order)
        frames = elt.push(tracker.push(feats), feats, final_total=n_out)
        pushes.append((frames, elt.fields, elt.sub_fields, elt.sub_bands))

    for s in sizes:
        if pos >= x.size:
            break
        push(framer.push(x[pos : pos + s]), None)
        pos += s
    push(framer.flush(), output_frames(framer.total, sr, p.fps))
    assert all(lipheight.elt_fields(f).tobytes() == a.tobytes() for f, a, _, _ in pushes)
    return pushes


def sub_frames(i: int, fields: np.ndarray, bands: np.ndarray) -> list[EltFrame]:
    """Frame ``i``'s sub-frames as EltFrames, from the ELT stage's rows."""
    return lipheight.elt_frames([i] * len(fields), fields, bands)


@pytest.mark.parametrize("fps", [12, 24, 60])
@pytest.mark.parametrize("how", ["whole", "10ms", "100ms", "random"])
def test_level_keys_equal_python(
    natural_speech: tuple[np.ndarray, int], speech: tuple[np.ndarray, int], fps: int, how: str
) -> None:
    """Same keys and lip heights, decided at the same pushes, for any look-ahead."""
    rng = np.random.default_rng(fps + 7)
    heard_between = False  # some sub-frame closed a frame the frames alone left open
    for x, sr in (natural_speech, speech):
        # quiet, faint (below the absolute floor) and digital-silence stretches too
        x = np.concatenate([x, np.zeros(sr // 3, x.dtype), (x * 0.0005).astype(x.dtype), x])
        p = make_params(sample_rate=sr, fps=fps)
        assert p.keys == "levels"
        pushes = elt_pushes(x, sr, p, chunk_sizes(x.size, how, rng))
        keys: dict[bool, list[int]] = {}
        for la, with_fields, with_sub in (
            (0, True, True),
            (1, False, True),
            (p.lookahead_frames, True, True),
            (p.lookahead_frames, True, False),
            (3, True, True),
            (OFFLINE, True, True),
        ):
            got_f, ref_f = LimitedFilter(p, la), ReferenceLevelFilter(p, la)
            decided: list[int] = []
            for part, cols, sub, sub_b in pushes:
                if with_sub:
                    got = got_f.push_many(
                        part, cols if with_fields else None, sub_fields=sub, sub_bands=sub_b
                    )
                    ref = [
                        d
                        for f, sf, sb in zip(part, sub, sub_b, strict=True)
                        for d in ref_f.push(f, sub_frames(f.index, sf, sb))
                    ]
                else:
                    got = got_f.push_many(part, cols)
                    ref = [d for f in part for d in ref_f.push(f)]
                assert [(f.index, k, repr(v)) for f, k, v in got] == [
                    (f.index, k, repr(v)) for f, k, v in ref
                ], (fps, how, la)
                assert all(type(k) is int and type(v) is float for _, k, v in got)
                decided += [k for _, k, _ in got]
            got, ref = got_f.flush(), ref_f.flush()
            decided += [k for _, k, _ in got]
            assert [(f.index, k, v) for f, k, v in got] == [(f.index, k, v) for f, k, v in ref]
            assert got_f.next_t == ref_f.next_t == sum(len(part) for part, *_ in pushes)
            assert (got_f.lo, got_f.hi) == (ref_f.lo, ref_f.hi)
            assert set(ref_f.out) == {0, 1, 2}  # every drawing occurs
            if la == p.lookahead_frames:
                keys[with_sub] = decided
        heard_between |= any(
            a == 0 and b != 0 for a, b in zip(keys[True], keys[False], strict=True)
        )
    assert heard_between


def test_level_keys_one_frame_at_a_time(natural_speech: tuple[np.ndarray, int]) -> None:
    """``push`` frame by frame gives what ``push_many`` gives."""
    x, sr = natural_speech
    p = make_params(sample_rate=sr)
    frames = [f for part, *_ in elt_pushes(x, sr, p, [x.size]) for f in part]
    a, b = LimitedFilter(p, 1), LimitedFilter(p, 1)
    one = [d for f in frames for d in a.push(f)] + a.flush()
    many = b.push_many(frames[:100]) + b.push_many(frames[100:]) + b.flush()
    assert [(f.index, k, v) for f, k, v in one] == [(f.index, k, v) for f, k, v in many]
    assert len(one) == len(frames)


def test_level_keys_checks_its_inputs() -> None:
    fields, c = np.zeros((3, kernels.ELT_FIELDS)), np.zeros(kernels.LEVEL_CONSTS)
    lab = np.full(3, np.nan)
    st = np.zeros(kernels.LEVEL_STATE)
    sub, sub_p = np.zeros((3, 2, kernels.ELT_FIELDS)), np.full((2, 3), np.nan)

    def keys(*args: Any, sub: Any = sub, sub_p: Any = sub_p, at: int = 0) -> None:
        kernels.level_keys(*args, sub, sub_p, at)

    keys(fields, 0, 0, 0, 1, False, st, c, lab)  # consistent
    with pytest.raises(ValueError, match="inconsistent"):
        keys(fields[:, :12], 0, 0, 0, 1, False, st, c, lab)
    with pytest.raises(ValueError, match="inconsistent"):
        keys(fields, 0, 0, 0, 1, False, st[:4], c, lab)
    with pytest.raises(ValueError, match="inconsistent"):  # frame 3 not held
        keys(fields, 5, 5, 5, 1, False, st, c, lab)
    with pytest.raises(ValueError, match="inconsistent"):  # deciding beyond arrivals
        keys(fields, 0, 1, 2, 1, False, st, c, lab)
    with pytest.raises(ValueError, match="inconsistent"):  # a probability short
        keys(fields, 0, 0, 0, 1, False, st, c, lab[:2])
    with pytest.raises(ValueError, match="inconsistent"):  # a sub-frame short
        keys(fields, 0, 0, 0, 1, False, st, c, lab, sub=sub[:2])
    with pytest.raises(ValueError, match="inconsistent"):  # phases that disagree
        keys(fields, 0, 0, 0, 1, False, st, c, lab, sub_p=sub_p[:1])
    with pytest.raises(ValueError, match="inconsistent"):  # probabilities past their buffer
        keys(fields, 0, 0, 0, 1, False, st, c, lab, at=1)
    with pytest.raises(ValueError, match="inconsistent"):  # more phases than state slots
        many = kernels.MAX_SUBFRAMES + 1
        keys(
            fields, 0, 0, 0, 1, False, st, c, lab,
            sub=np.zeros((3, many, kernels.ELT_FIELDS)), sub_p=np.zeros((many, 3)),
        )  # fmt: skip
    with pytest.raises(ValueError, match="inconsistent"):  # LOOKAHEAD_OFFLINE is -1 only
        keys(fields, 0, 0, 0, kernels.LOOKAHEAD_OFFLINE - 1, False, st, c, lab)


def test_elt_stage_state_is_bounded(natural_speech: tuple[np.ndarray, int]) -> None:
    """In 100 ms chunks the buffers never grow; after a long push they shrink back."""
    x, sr = natural_speech
    p = make_params(sample_rate=sr)
    framer, tracker, elt = Framer(sr), lipheight.LipHeightTracker(p), lipheight.EltStage(p)

    def feed(w: np.ndarray) -> None:
        feats = formants.analyse(w, sr, p.lpc_cutoff_hz, p.lpc_order)
        elt.push(tracker.push(feats), feats)

    step = sr // 10
    for i in range(0, x.size // 2, step):
        feed(framer.push(x[i : i + step]))
        assert elt._buf.shape[1] == elt._capacity < 30
    feed(framer.push(np.concatenate([x, x])))  # a long push
    assert elt._buf.shape[1] > 4 * elt._capacity
    feed(framer.push(x[:step]))
    assert elt._buf.shape[1] == elt._capacity
    assert int(elt._state[kernels.ES_HELD]) <= 2 * elt.reach + 1
