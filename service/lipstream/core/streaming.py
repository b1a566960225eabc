"""lipstream's limited-animation filter: the paper's §3.2, causal, with fixes.

Theory of operation
-------------------
Frames arrive one at a time (:class:`~lipstream.core.lipheight.EltFrame`, at fps).
Frame ``t`` is decided when frame ``t + L`` has arrived (``L`` = look-ahead in frames)
or at :meth:`LimitedFilter.flush`; it is emitted once and never revised.  The
offline form is the same code with ``L = params.OFFLINE`` (no limit: everything decided
at flush), so the streaming form converges to it as ``L`` grows, by construction.

What is kept from the paper: peak-wise thresholds (Eq. 3–5) over segments between
cut points, key frames at the local maxima of the ELT plus samples that keep key
frames at most a disk apart, the afterimage interpolation (2-frame dilation, then
erosion of blanks with 1 between 0 and 2) and emphasis of long holds (Table 2).

Where the paper needs the future, the causal rule used here:

* normalisation to 0..1: running min/max over every frame seen so far (``t + L``),
  started from a prior range (``PRIOR_LO``, ``PRIOR_HI``) so the first syllable is
  not blown up;
* segment min/max: over the part of the segment seen so far;
* sampling: rule-based, a key frame whenever ``disk`` frames passed without one
  (deterministic, no random disk needed);
* a blank run whose tail key is not yet visible holds its head value (``V1``);
* emphasis (D6): a hold is broken when it *reaches* the paper's minimum length
  (6 frames at 24 fps) — a 1 inside a hold of 2, a 0 inside a hold of 1 —
  instead of at its middle, which would need the hold's end.

Departures that fix the closures (docs/METHOD.md; what each buys: bench/RESULTS.md,
"Departures from the paper (each switched off in turn)"):

* D4 closure/silence frames from the acoustic detector are key frames of value 0;
* D5 ELT valleys (the paper's cut points) are key frames too; a valley at least
  ``min_valley_depth`` below the preceding peak is closed (0), a shallower one keeps
  Eq. 5's value; closed keys are protected: dilation never overwrites them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from lipstream.core import kernels
from lipstream.core.formants import N_BANDS
from lipstream.core.labial import CompiledLabialStage, LabialModel, subframes
from lipstream.core.labial import default_model as default_labial_model
from lipstream.core.lipheight import EltFrame, elt_fields
from lipstream.core.params import (
    EMPH_MID,
    OFFLINE,
    Lookahead,
    Params,
    check_lookahead,
    scale_frames,
)

FloatArray = npt.NDArray[np.float64]

PRIOR_LO = 0.0
PRIOR_HI = 0.55
HISTORY_S = 1.0  # seconds: how far back a segment's min/max is looked for

# D10, key images by level (``keys="levels"``, the default): what each drawing means.
#: A frame the D4 detector flags closes when it is this far (dB) below the speech level...
CLOSE_REL_DB = -12.0
#: ... or when it is the power minimum of its neighbourhood (t-2 .. t+1); the frame after
#: such a dip stays closed while it is flagged and within this many dB of it.
DIP_SPREAD_DB = 6.0
#: Pause: this far (dB) below the speech level, or this close above the noise floor.
PAUSE_REL_DB = -25.0
PAUSE_OVER_FLOOR_DB = 6.0
#: Hysteresis of ``open``: a frame opens from ``open_level`` + this (normalised height)
#: and stays open down to ``open_level`` - this.
OPEN_HYSTERESIS = 0.1
#: Absolute floor (dBFS, band power against a full-scale sine): below it the mouth is
#: closed and the frame neither opens the mouth nor widens the normalisation range, so a
#: stream that starts after digital silence does not open fully on its first faint sound.
ABS_FLOOR_DBFS = -60.0
FULL_SCALE_SINE_DB = 10.0 * math.log10(0.5 * 32768.0**2)  # power_db of a full-scale sine


#: Rows of the buffers of the level rule's frames (it holds two before the next decision,
#: the look-ahead and a push's frames; more for long pushes, given back after them).
LEVEL_ROWS = 8
_NO_BANDS = np.zeros((0, N_BANDS))


@dataclass(slots=True)
class _Key:
    value: int  # tentative value (final for closed keys)
    protected: bool


class LimitedFilter:
    """Causal §3.2 with look-ahead ``lookahead`` frames (``params.OFFLINE``: the whole
    utterance, every frame decided at :meth:`flush`; :attr:`Params.lookahead` is a
    stream's).

    ``labial``: the lip-closure model of D11 (``keys="levels"`` with ``labial_closure``
    only; default: the packaged one), run by ``labial.CompiledLabialStage``.
    """

    def __init__(self, p: Params, lookahead: Lookahead, labial: LabialModel | None = None) -> None:
        self.p = p
        self.L: Lookahead = check_lookahead(lookahead)
        self.disk = scale_frames(p.disk, p.fps)
        self.emph = scale_frames(EMPH_MID, p.fps)
        self.history = max(self.disk * 2, round(HISTORY_S * p.fps))
        self.frames: list[EltFrame] = []  # frames[k - base]
        self.base = 0
        self.lo = PRIOR_LO
        self.hi = PRIOR_HI
        self.next_t = 0
        self.out: list[int] = []  # recent outputs, out[k - out_base]
        self.out_base = 0
        self.cuts: list[int] = [0]  # cut points seen (frame indices)
        self.keyflag: dict[int, bool] = {}  # finalised key status of frames
        self.last_key = -(10**9)
        self._limit = 0  # decision horizon of the frame being decided
        self.levels = p.keys == "levels"
        self._floor_db = FULL_SCALE_SINE_DB + ABS_FLOOR_DBFS
        # levels (D10): the fields of frames max(0, next_t - 2) .. (rows of kernels.E_*
        # columns: frame _lv_base at row _lv_at of a buffer, _lv_n of them) and their D11
        # lip-closure probabilities (NaN: not known yet), the rule's state and constants
        self._lv_buf: FloatArray = np.zeros((LEVEL_ROWS, kernels.ELT_FIELDS))
        self._lv_pbuf: FloatArray = np.full(LEVEL_ROWS, np.nan)
        self._lv_at = 0
        self._lv_n = 0
        self._lv_base = 0
        self._lv_state = np.zeros(kernels.LEVEL_STATE)
        self._lv_state[kernels.LS_LO] = PRIOR_LO
        self._lv_state[kernels.LS_HI] = PRIOR_HI
        #: D11's sub-frames (the ELT stage's, ``labial.SUBFRAMES`` phases) of the frames
        #: held, and their probabilities, beside _lv_buf and _lv_pbuf
        self.subframes = subframes(p)
        self._lv_sub: FloatArray = np.full((LEVEL_ROWS, self.subframes, kernels.ELT_FIELDS), np.nan)
        # (one row a phase: each phase's probabilities one contiguous buffer)
        self._lv_subp: FloatArray = np.full((self.subframes, LEVEL_ROWS), np.nan)
        c = np.zeros(kernels.LEVEL_CONSTS)
        c[kernels.LC_OPEN_LEVEL] = p.open_level
        c[kernels.LC_ABS_FLOOR_DB] = self._floor_db
        c[kernels.LC_CLOSE_REL] = CLOSE_REL_DB
        c[kernels.LC_DIP_SPREAD] = DIP_SPREAD_DB
        c[kernels.LC_PAUSE_REL] = PAUSE_REL_DB
        c[kernels.LC_PAUSE_OVER_FLOOR] = PAUSE_OVER_FLOOR_DB
        c[kernels.LC_OPEN_HYST] = OPEN_HYSTERESIS
        #: D11: the lip-closure probabilities of the frames held (_lv_pbuf)
        self._labial: CompiledLabialStage | None = None
        if self.levels and p.labial_closure:
            model = labial if labial is not None else default_labial_model()
            self._labial = CompiledLabialStage(model, lookahead, p.fps, self.subframes)
            c[kernels.LC_LABIAL_ON], c[kernels.LC_LABIAL_REOPEN] = model.on, model.reopen
            c[kernels.LC_LABIAL_LOW_MIN] = model.low_min
        self._lv_consts = c

    # -------------------------------------------------------------- helpers
    def _e(self, k: int) -> float:
        return self.frames[k - self.base].height

    def _n(self) -> int:
        return self.base + len(self.frames)

    def _is_cut(self, k: int) -> bool:
        if k == 0:
            return True
        if k <= self.base or k + 1 >= self._n():
            return False
        e0, e1, e2 = self._e(k - 1), self._e(k), self._e(k + 1)
        return e2 - e1 > 0 and e1 - e0 <= 0

    def _is_peak(self, k: int) -> bool:
        if k <= self.base or k + 1 >= self._n():
            return False
        e0, e1, e2 = self._e(k - 1), self._e(k), self._e(k + 1)
        return e1 > e0 and e1 >= e2

    def _closed_cue(self, k: int) -> bool:
        f = self.frames[k - self.base]
        return self.p.closure_detect and (f.closure or f.silence)

    def _finalise(self, k: int) -> None:
        """Key status of frame k (needs frame k + 1, or the end of the stream)."""
        if k in self.keyflag:
            return
        if self._is_cut(k) and k > 0:
            self.cuts.append(k)
        key = self._is_peak(k) or self._closed_cue(k)
        if self.p.valley_keys and k > 0 and self._is_cut(k):
            key = True
        if not key and k - self.last_key >= self.disk:
            key = True  # rule-based sampling: never more than a disk without a key
        self.keyflag[k] = key
        if key:
            self.last_key = k

    def _segment(self, k: int) -> tuple[int, int]:
        """[start, end) of k's segment, as far as it is visible."""
        start = 0
        for c in reversed(self.cuts):
            if c <= k:
                start = c
                break
        end = self._n()
        for c in self.cuts:
            if c > k:
                end = c
                break
        return max(start, self.base), end

    def _quantise(self, k: int) -> int:
        """Eq. 3–5 on frame k with the thresholds of its (visible) segment."""
        a, b = self._segment(k)
        hs = [self._e(i) for i in range(a, b)]
        lo, hi = min(hs), max(hs)
        span = max(self.hi - self.lo, 1e-9)
        t1 = lo + self.p.tau1 * span  # Eq. 3 (τ in normalised units)
        t2 = (hi - lo) / 2 + lo + self.p.tau2 * span  # Eq. 4
        e = self._e(k)
        return 0 if e <= t1 else (1 if e <= t2 else 2)  # Eq. 5

    def _norm(self, k: int) -> float:
        return (self._e(k) - self.lo) / max(self.hi - self.lo, 1e-9)

    def _level(self, k: int) -> int:
        """D7: the absolute opening of frame k: its normalised height against
        ``part_level`` and ``open_level`` (Eq. 2's idea with the running range)."""
        n = self._norm(k)
        return 0 if n < self.p.part_level else (1 if n < self.p.open_level else 2)

    def _value(self, k: int) -> int:
        """The value a frame would take on its own: Eq. 5, or (D7) Eq. 5's
        per-peak thresholds capped by the absolute level."""
        q = self._quantise(k)
        if self.p.quantiser == "eq5":
            return q
        return min(q, self._level(k)) if q < 2 else self._level(k)

    def _prev_peak(self, k: int) -> int | None:
        for i in range(k - 1, max(self.base, k - self.history), -1):
            if self.keyflag.get(i, False) and self._is_peak(i):
                return i
        return None

    def _key(self, k: int) -> _Key:
        if self._closed_cue(k):
            return _Key(0, True)
        if self._is_peak(k):
            v = self._value(k)
            if self.p.quantiser == "level" and self._norm(k) >= self.p.part_level:
                v = max(1, v)  # one opening per peak
            return _Key(v, False)
        if self.p.valley_keys and k > 0 and self._is_cut(k):
            pk = self._prev_peak(k)
            depth = 0.0 if pk is None else (self._e(pk) - self._e(k)) / max(self.hi - self.lo, 1e-9)
            if self.p.quantiser == "eq5":
                if depth >= self.p.min_valley_depth and self._norm(k) <= self.p.valley_close_below:
                    return _Key(0, True)
                return _Key(max(1, self._quantise(k)), False)
            if depth >= self.p.close_valley_depth:
                return _Key(0, True)  # a deep valley closes, whatever its level
            v = self._level(k)
            if pk is not None and depth >= self.p.min_valley_depth:
                # one closing per peak: a real valley is below the peak before it
                v = min(v, max(0, self._key(pk).value - 1))
            return _Key(v, v == 0)
        return _Key(self._value(k), False)

    def _known_key(self, k: int) -> bool:
        """Whether frame k is a key frame, as far as the decision horizon allows."""
        return k < self._limit and self.keyflag.get(k, False)

    def _dilated(self, k: int) -> int | None:
        """Value of frame k after the 2-frame dilation, or None if still blank."""
        kk = self._known_key(k)
        nk = self._known_key(k + 1) and k + 1 < self._n()
        if kk:
            key = self._key(k)
            if nk and not key.protected:
                return max(key.value, self._key(k + 1).value)
            return key.value
        if nk:
            return self._key(k + 1).value
        return None

    def _decide(self, t: int) -> int:
        # D9: dilation and erosion look at most `horizon` frames past t, so that the
        # offline form takes the same decisions as the default 1-frame look-ahead.
        self._limit = self._n() if self.p.horizon == 0 else t + self.p.horizon
        d = self._dilated(t)
        if d is None:
            # Blank run: from after the previous non-blank frame to before the next.
            a = t
            while a - 1 >= self.out_base and a - 1 >= self.base and self._dilated(a - 1) is None:
                a -= 1
            v1 = self.out[a - 1 - self.out_base] if a - 1 >= self.out_base else None
            b = t
            n = self._n()
            n = min(n, self._limit)
            while b < n and self._dilated(b) is None and b in self.keyflag:
                b += 1
            v2 = self._dilated(b) if b < n and b in self.keyflag else None
            if v2 is None:
                # Tail not visible yet: the frame's own Eq. 5 value, never above the
                # head (an afterimage does not reopen a closing mouth).  With no
                # look-ahead at all no key frame is known when a frame is decided,
                # so a rising ELT opens the mouth as it comes (degraded L = 0 mode).
                q = self._value(t)
                rising = self.L == 0 and t > self.base and self._e(t) > self._e(t - 1)
                d = q if v1 is None or rising else min(v1, q)
            elif v1 is None:
                d = v2
            else:
                length = b - a
                half = length // 2
                pos = t - a
                d = v1 if pos < half else v2
                if {v1, v2} == {0, 2} and (
                    (length % 2 and pos == half)
                    or (length % 2 == 0 and length >= 2 and pos in (half - 1, half))
                ):
                    d = 1
        if self.p.causal_emphasis and d in (1, 2):
            run = self.emph - 1
            recent = self.out[-run:] if run > 0 else []
            if len(recent) == run and all(v == d for v in recent):
                protected = self.keyflag.get(t, False) and self._key(t).protected
                if not protected:
                    d = 1 if d == 2 else 0  # Table 2 (b)/(e), at the hold's 6th frame
        return d

    # -------------------------------------------------------------- stream API
    def push(self, f: EltFrame) -> list[tuple[EltFrame, int, float]]:
        """Add one ELT frame; return the frames decided now as (frame, key, lip 0..1)."""
        if self.levels:
            return self._levels_step([f], final=False)
        self.frames.append(f)
        if math.isfinite(f.height):
            self.lo = min(self.lo, f.height)
            self.hi = max(self.hi, f.height)
        n = self._n()
        if n >= 2:
            self._finalise(n - 2)
        out = []
        if self.L is not OFFLINE:
            while self.next_t + self.L < n:
                out.append(self._emit())
        self._trim()
        return out

    def push_many(
        self,
        frames: Sequence[EltFrame],
        fields: FloatArray | None = None,
        bands: npt.NDArray[np.floating[Any]] | None = None,
        sub_fields: FloatArray | None = None,
        sub_bands: npt.NDArray[np.floating[Any]] | None = None,
    ) -> list[tuple[EltFrame, int, float]]:
        """:meth:`push` for consecutive frames, in order (``keys="levels"``: one
        ``kernels.level_keys`` call for all of them).  ``fields`` and ``bands``: the
        frames' fields and bands as ``EltStage.fields`` and ``EltStage.bands`` hold them
        (else they are read from the frames); ``sub_fields`` and ``sub_bands``: their
        sub-frames, as ``EltStage.sub_fields`` and ``EltStage.sub_bands`` (without them,
        D11 hears no sub-frame)."""
        if self.levels:
            return self._levels_step(frames, False, fields, bands, sub_fields, sub_bands)
        return [d for f in frames for d in self.push(f)]

    def flush(self) -> list[tuple[EltFrame, int, float]]:
        if self.levels:
            return self._levels_step((), final=True)
        n = self._n()
        for k in range(max(0, n - 2), n):
            self._finalise(k)
        out = []
        while self.next_t < n:
            out.append(self._emit())
        return out

    def _levels_step(
        self,
        frames: Sequence[EltFrame],
        final: bool,
        fields: FloatArray | None = None,
        bands: npt.NDArray[np.floating[Any]] | None = None,
        sub_fields: FloatArray | None = None,
        sub_bands: npt.NDArray[np.floating[Any]] | None = None,
    ) -> list[tuple[EltFrame, int, float]]:
        """D10, key images by level (``keys="levels"``), compiled: ``kernels.level_keys``.

        The drawing of frame t from what the frame is, not from its ELT peak.  Closed
        (0): a pause (silence flag, D2's voiceless period, ``PAUSE_REL_DB`` below the
        speech level or ``PAUSE_OVER_FLOOR_DB`` above the noise floor, under the absolute
        floor) or a closure (a D4-flagged frame that is the power minimum of t-2 .. t+1,
        follows such a dip within ``DIP_SPREAD_DB``, or lies ``CLOSE_REL_DB`` below the
        speech level).  Otherwise open (2) from ``open_level`` + ``OPEN_HYSTERESIS`` of the
        normalised height (an open mouth stays open down to ``open_level`` -
        ``OPEN_HYSTERESIS``), partly open (1) below it, and a 1↔2 change that the next
        frame would undo is held (no one-frame flicker).  Reads frames t-2 .. t+1 (t+1
        only with a look-ahead; at the end of the stream the last frame stands in for it).
        Only frames with a finite height above the absolute floor widen the normalisation
        range, so noise and faint sounds never make the mouth's widest opening.
        """
        if not frames and not final:
            return []
        n_before = self._n()
        nf, ns = len(frames), self.subframes
        given = sub_fields is not None and sub_fields.shape == (nf, ns, kernels.ELT_FIELDS)
        if frames:
            self.frames.extend(frames)
            if fields is None or fields.shape != (nf, kernels.ELT_FIELDS):
                fields = elt_fields(frames)
            at = self._lv_append(fields, sub_fields if given else None)
            if not self.p.closure_detect:  # D4 off: no frame counts as flagged
                self._lv_buf[at : at + nf, kernels.E_CLOSURE] = 0.0
        st = self._lv_state
        held = slice(self._lv_at, self._lv_at + self._lv_n)
        args = (
            self._lv_buf[held],
            self._lv_base,
            n_before,
            self.next_t,
            kernels.LOOKAHEAD_OFFLINE if self.L is OFFLINE else self.L,
            final,
            st,
            self._lv_consts,
            self._lv_pbuf[held],  # (D11's probabilities, beside the fields; NaN: not known)
            self._lv_sub[held],
            self._lv_subp,
            self._lv_at,
        )
        if self._labial is None:
            keys, lips = kernels.level_keys(*args)
        else:
            # D11 first, in the same call: the probabilities of every frame whose t + reach
            # has arrived, from the fields and bands of the frames arriving
            if not frames:
                bands = _NO_BANDS
            elif bands is None or len(bands) != len(frames):
                bands = np.array([f.bands for f in frames], np.float64)
            model = self._labial.model.record
            # the arriving frames' sub-frames, phase by phase (not given: no bands, so no
            # probability)
            if given and sub_bands is not None and len(sub_bands) == nf:
                assert sub_fields is not None
                sf = np.ascontiguousarray(sub_fields.transpose(1, 0, 2))
                sb = np.ascontiguousarray(np.asarray(sub_bands, np.float64).transpose(1, 0, 2))
            else:
                sf = np.full((ns, nf, kernels.ELT_FIELDS), np.nan)
                sb = np.zeros((ns, nf, 0))
            keys, lips = kernels.level_keys_labial(
                *args[:9],
                np.ascontiguousarray(bands, np.float64),
                self._labial.state,
                model,
                *args[9:],
                sf,
                sb,
            )
        t0 = self.next_t
        ks: list[int] = keys.tolist()
        self.next_t += len(ks)
        self.out.extend(ks)
        self.lo, self.hi = float(st[kernels.LS_LO]), float(st[kernels.LS_HI])
        fr, b = self.frames, self.base
        out = [
            (fr[t - b], k, lip)
            for t, k, lip in zip(range(t0, self.next_t), ks, lips.tolist(), strict=True)
        ]
        self._trim()
        keep = max(0, self.next_t - 2) - self._lv_base
        if keep > 0:
            self._lv_at += keep
            self._lv_n -= keep
            self._lv_base += keep
        return out

    def _lv_append(self, fields: FloatArray, sub: FloatArray | None = None) -> int:
        """Hold the fields of ``len(fields)`` more frames and of their sub-frames (None:
        unknown, NaN) after those held, the buffers compacted, grown or given back as
        needed; returns the row of the first."""
        n, held, ns = len(fields), self._lv_n, self.subframes
        cap = len(self._lv_buf)
        rows = slice(self._lv_at, self._lv_at + held)
        if held + n > cap or (cap > 4 * LEVEL_ROWS and held + n <= LEVEL_ROWS):
            size = max(LEVEL_ROWS, held + n, 2 * cap if held + n > cap else 0)
            buf, pbuf = np.empty((size, kernels.ELT_FIELDS)), np.full(size, np.nan)
            sbuf = np.full((size, ns, kernels.ELT_FIELDS), np.nan)
            spbuf = np.full((ns, size), np.nan)
            buf[:held], pbuf[:held] = self._lv_buf[rows], self._lv_pbuf[rows]
            sbuf[:held], spbuf[:, :held] = self._lv_sub[rows], self._lv_subp[:, rows]
            self._lv_buf, self._lv_pbuf, self._lv_at = buf, pbuf, 0
            self._lv_sub, self._lv_subp = sbuf, spbuf
        elif self._lv_at + held + n > cap:  # to the front (numpy copies overlaps right)
            self._lv_buf[:held], self._lv_pbuf[:held] = self._lv_buf[rows], self._lv_pbuf[rows]
            self._lv_sub[:held], self._lv_subp[:, :held] = (
                self._lv_sub[rows],
                self._lv_subp[:, rows],
            )
            self._lv_pbuf[held:] = np.nan
            self._lv_subp[:, held:] = np.nan
            self._lv_at = 0
        at = self._lv_at + held
        self._lv_buf[at : at + n] = fields  # (their probabilities: NaN, rows never written)
        self._lv_sub[at : at + n] = np.nan if sub is None else sub
        self._lv_n += n
        return at

    def _emit(self) -> tuple[EltFrame, int, float]:
        t = self.next_t
        key = self._decide(t)
        self.out.append(key)
        self.next_t += 1
        f = self.frames[t - self.base]
        lip = min(1.0, max(0.0, (f.height - self.lo) / max(self.hi - self.lo, 1e-9)))
        return f, key, lip

    def _trim(self) -> None:
        if self.L is OFFLINE:
            return
        keep = self.next_t - self.history
        if keep > self.base:
            drop = keep - self.base
            del self.frames[:drop]
            self.base = keep
            for k in [k for k in self.keyflag if k < keep - 1]:
                del self.keyflag[k]
            self.cuts = [c for c in self.cuts if c >= keep] or [self.cuts[-1]]
        ok = self.next_t - self.history
        if ok > self.out_base:
            del self.out[: ok - self.out_base]
            self.out_base = ok
