"""Lip closure heard in the audio: how likely each ELT frame is a bilabial (p, b, m).

Theory of operation
-------------------
The level rule of the key filter (D10, :mod:`lipstream.core.streaming`) closes the mouth
on pauses and on power dips the D4 detector flags.  A nasal murmur ([m]) is loud and
often dips less than the rule asks, and most of the dips it closes are t/k/d/n
closures, where the lips stay apart.  This stage gives every frame ``t`` the probability
that the lips are closed (D11), from the cues that tell a bilabial:

* the spectral shape of frames ``t - 2 .. t + 1`` (the 18 mel bands against the loudest):
  a murmur or voice bar keeps its energy below 500 Hz;
* the balance below 500 Hz against above 1 kHz, and 0.8–1.3 kHz against 1.3–2.5 kHz
  (the antiresonance of [m] lies near 1 kHz, that of [n] higher);
* the power against the speech level, the low-band ratio, voicing and F1;
* how far the energy above 1 kHz and the whole power fell from their maxima over the
  previous 6 frames (the transition out of the vowel before).

Each frame's cues (:func:`frame_row`, ``N_ROW`` numbers) are taken relative to the stream's
own running mean over its speech frames (:func:`normalise`: a synthesiser, a voice or
a microphone is compared with itself, as the viseme cues are; the mean starts at the
training speech's, worth 0.4 s, and forgets in 8 s), kept for the 6 frames before ``t``,
and the stacked vector (:func:`frame_features`) goes through a logistic regression whose
weights are data (``lipstream/data/labial_model.json``, trained by ``python -m
training.closures`` on the synthesiser families and natural recordings; MBROLA never).

The key filter uses it twice (``kernels.level_keys``): in a run of frames of probability
``≥ on``, the first frame whose energy is mostly below 400 Hz (``low_ratio ≥ low_min``: a
murmur or voice bar, an [m] the power rule missed) and whose normalised height is below
the open level (a frame the level rule would show open is a vowel, not a closure) closes,
once a run (the run's first frame is often still the vowel's; closing every such frame
closed the fading tails of rounded vowels); and
a D4 closure whose probability is ``< reopen`` stays partly open (a t/k/n
closure is not shown as closed lips).  Pauses are unaffected.  The first rule also runs
on each frame's sub-frames (:data:`SUBFRAMES`: the frame as it would be read 10, 20 and
30 ms earlier, each phase a stage of its own on the same model), and the frame closes when
any of them does: a murmur shorter than a frame's period often falls between two frames.

Look-ahead and chunk invariance: ``p(t)`` reads frames ``t - 6 .. t + R`` with ``R =
min(1, look-ahead)`` (``params.OFFLINE``: 1); a frame past the last one stands for it
only at the end of the stream.  The stage works frame by frame in plain floats (a push
brings one to five frames, for which numpy's calls cost more than the arithmetic), so the
probabilities are the same bits however the audio is split.

Two forms: :class:`LabialStage`, the functions above in plain Python, is the
specification (and what ``bench.closures`` trains on); :class:`CompiledLabialStage`, which
the key filter runs, is the same loop compiled (``kernels.labial_push``: the same
operations in the same order, about 2 µs a frame against 30; its state one record,
:data:`STATE`, of fixed size, and one more per sub-frame phase).
``tests/core/test_labial.py`` checks that they give the same bits, frame for frame, for
any chunking.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from importlib import resources
from operator import mul, sub
from typing import Any

import numpy as np
import numpy.typing as npt

from lipstream.core import kernels
from lipstream.core.formants import N_BANDS, band_edges
from lipstream.core.params import PAPER_FPS, Lookahead, Params, lookahead_reach

FloatArray = npt.NDArray[np.float64]

#: Frames before t whose maxima the drop cues compare against.
HISTORY = 6
#: Sub-frames: the rule also runs on each frame as it would be read 10, 20 and 30 ms
#: earlier (the 100 Hz frames between two output frames; ``lipheight.EltStage``), each
#: phase a stage and a run of its own, and closes the frame when any of them closes (a
#: murmur shorter than a frame's period often falls between two frames: bench/RESULTS.md,
#: "Closures heard (D11), voices held out").  Earlier only, so no more look-ahead.
SUBFRAMES = 3
#: The offsets (frames) whose cues are stacked, before the future is cut to the reach.
OFFSETS: tuple[int, ...] = (-2, -1, 0, 1)
#: Band-shape floor (log10 units below the loudest band), as visemes.BAND_SHAPE_MIN.
SHAPE_MIN = -6.0
REL_MIN_DB = -60.0
F1_RANGE_HZ = (100.0, 3000.0)
F1_MISSING_HZ = 500.0
#: Band sums (Hz) of the balance cues.
LOW_HZ = (0.0, 500.0)
HIGH_HZ = (1000.0, math.inf)
ANTI_M_HZ = (800.0, 1300.0)
ANTI_N_HZ = (1300.0, 2500.0)

#: Per-frame cues: the balances, relative power, low ratio, voicing, log F1, the band
#: shape, then the energy above 1 kHz and the power (dB; for the drop cues).
SCALARS = ("low_minus_high", "anti_m_minus_n", "rel_level", "low_ratio", "voicing", "log_f1")
N_ROW = len(SCALARS) + N_BANDS + 2
_HI, _PDB = N_ROW - 2, N_ROW - 1
N_FEATURES = len(OFFSETS) * (len(SCALARS) + N_BANDS) + 2
#: The cues taken relative to the stream's running mean (all but the two dB levels, whose
#: drops are relative already).
N_NORM = len(SCALARS) + N_BANDS
#: Running mean (at 24 fps): the prior's weight and the memory, in frames (as
#: visemes.CUE_NORM_PRIOR_24 / CUE_NORM_MEMORY_24).
NORM_PRIOR_24 = 10.0
NORM_MEMORY_24 = 200.0

#: Frames whose normalised cues the compiled stage keeps: those the stacking reads,
#: t − 2 .. t + 1 (the reach is at most 1); and whose two dB levels it keeps: those the
#: drops read, t − HISTORY .. t + 1.
CUE_RING = max(OFFSETS) - min(OFFSETS) + 1
LEVEL_RING = HISTORY + 2

#: The compiled stage's settings and state (:class:`CompiledLabialStage`,
#: ``kernels.labial_push``), one record: the reach and the running mean's memory
#: (frames); frames pushed, the next frame whose probability is due, the running mean's
#: count and cues; the normalised cues of the last ``CUE_RING`` frames (frame ``k`` at
#: row ``k % CUE_RING``) with whether each had bands, and the energy above 1 kHz and the
#: power (dB) of the last ``LEVEL_RING``.  float64 throughout: the cues are the
#: plain-Python stage's bits.
STATE = np.dtype(
    [
        ("reach", np.int64),
        ("memory", np.float64),
        ("pushed", np.int64),
        ("next", np.int64),
        ("count", np.float64),
        ("mean", np.float64, (N_NORM,)),
        ("cues", np.float64, (CUE_RING, N_NORM)),
        ("banded", np.uint8, (CUE_RING,)),  # (0/1: numba has no nested bool arrays)
        ("levels", np.float64, (LEVEL_RING, 2)),
    ]
)
#: What ``kernels.labial_push`` reads of a model, one record (one per model, shared by
#: the stages): the logistic's weights and bias with the standardisation folded in (as
#: :meth:`LabialModel.probability` uses them), the stacking (:data:`OFFSETS`,
#: :data:`HISTORY`), the band runs of the balances (first, end) and the clamps of
#: :func:`frame_row`.
MODEL = np.dtype(
    [
        ("weights", np.float64, (N_FEATURES,)),
        ("bias", np.float64),
        ("offsets", np.int64, (len(OFFSETS),)),
        ("history", np.int64),
        ("ranges", np.int64, (4, 2)),
        ("rel_min_db", np.float64),
        ("f1_min", np.float64),
        ("f1_max", np.float64),
        ("f1_missing", np.float64),
        ("shape_min", np.float64),
    ]
)

MODEL_PACKAGE = "lipstream"
MODEL_RESOURCE = ("data", "labial_model.json")
MODEL_VERSION = 1


def subframes(p: Params) -> int:
    """The sub-frame phases a stream's D11 runs (:data:`SUBFRAMES`; 0 without D11)."""
    return SUBFRAMES if p.keys == "levels" and p.labial_closure else 0


def _band_ranges() -> tuple[tuple[int, int], ...]:
    """The (first, end) band indices of the low, high, anti-m and anti-n sums (each a run
    of neighbouring bands)."""
    centre = band_edges()[1:-1]
    out = []
    for lo, hi in (LOW_HZ, HIGH_HZ, ANTI_M_HZ, ANTI_N_HZ):
        idx = np.flatnonzero((centre >= lo) & (centre < hi))
        out.append((int(idx[0]), int(idx[-1]) + 1))
    return tuple(out)


_RANGES = _band_ranges()


def _db(x: float) -> float:
    return 10.0 * math.log10(x) if x > 0.0 else -math.inf


def frame_row(fields: Sequence[float], bands: Sequence[float]) -> list[float] | None:
    """One ELT frame's cues (``N_ROW`` floats, :data:`SCALARS`, the band shape, the energy
    above 1 kHz and the power in dB) from its fields (``kernels.E_*`` order) and its
    ``N_BANDS`` log10 band energies; None without bands (a frame made by hand).

    In plain floats, frame by frame: a frame's cues are the same bits wherever it falls
    in a push (numpy's vector logarithms can round a value differently from their scalar
    tail), and for the one or two frames of a push this is cheaper than numpy's calls."""
    if len(bands) < N_BANDS:
        return None
    b = list(bands[:N_BANDS])
    power = [10.0**v for v in b]
    low, high, am, an = (_db(sum(power[i:j])) for i, j in _RANGES)
    pdb = fields[kernels.E_POWER_DB]
    rel = pdb - fields[kernels.E_LEVEL_DB]
    rel = 0.0 if math.isnan(rel) else min(0.0, max(REL_MIN_DB, rel))
    f1 = fields[kernels.E_F1]
    f1 = min(F1_RANGE_HZ[1], max(F1_RANGE_HZ[0], F1_MISSING_HZ if math.isnan(f1) else f1))
    lr, vo = fields[kernels.E_LOW_RATIO], fields[kernels.E_VOICING]
    top = max(b)
    return [
        low - high,  # (−inf − −inf: NaN, for a frame of digital silence; normalise zeroes it)
        am - an,
        rel,
        lr if math.isfinite(lr) else 0.0,
        vo if math.isfinite(vo) else 0.0,
        math.log(f1),
        *(min(0.0, max(SHAPE_MIN, v - top)) for v in b),
        high,
        pdb,
    ]


def normalise(
    row: list[float], speech: bool, mean: list[float], count: float, memory: float
) -> tuple[list[float], float]:
    """``row`` with its first :data:`N_NORM` cues taken relative to the running ``mean``
    (the mean over earlier speech frames); a speech frame then moves ``mean`` (in place,
    weight ``1 / count``, the count growing to ``memory``).  Returns the row and the new
    count."""
    head = row[:N_NORM]
    out = list(map(sub, head, mean))
    finite = all(map(math.isfinite, out))
    if speech and finite:
        count = min(count + 1.0, memory)
        w = 1.0 / count
        mean[:] = [m + (x - m) * w for x, m in zip(head, mean, strict=True)]
    if not finite:  # (a frame of digital silence: −inf balances)
        out = [x if math.isfinite(x) else 0.0 for x in out]
    return out + row[N_NORM:], count


def frame_features(rows: Sequence[list[float]], i: int, reach: int) -> list[float]:
    """The stacked features (``N_FEATURES`` floats) of frame ``rows[i]`` from the
    normalised rows around it (:func:`normalise`: finite): the cues of ``i + o`` for ``o``
    in :data:`OFFSETS` (future offsets cut to ``reach``; indices clamped to the rows
    given), then how far the energy above 1 kHz and the power fell from their maxima over
    the :data:`HISTORY` rows before (0 where not finite)."""
    last = len(rows) - 1
    per = len(SCALARS) + N_BANDS
    out: list[float] = []
    for o in OFFSETS:
        out += rows[min(last, max(0, i + min(o, reach)))][:per]
    back = [rows[min(last, max(0, i - k))] for k in range(1, HISTORY + 1)]
    here = rows[min(last, max(0, i))]
    drops = (
        max(r[_HI] for r in back) - here[_HI],
        max(r[_PDB] for r in back) - here[_PDB],
    )
    out += [d if math.isfinite(d) else 0.0 for d in drops]
    return out


def utterance_features(
    fields: FloatArray,
    bands: npt.NDArray[np.floating[Any]],
    row_mean: FloatArray,
    reach: int,
    fps: int,
) -> FloatArray:
    """The features ``(n, N_FEATURES)`` a :class:`LabialStage` computes for a whole
    utterance's ELT frames (its running mean starting at ``row_mean``), for training;
    rows of frames without bands are NaN."""
    mean = [float(v) for v in row_mean]
    k = fps / PAPER_FPS
    count, memory = NORM_PRIOR_24 * k, NORM_MEMORY_24 * k
    rows: list[list[float]] = []
    for f, b in zip(fields.tolist(), np.asarray(bands, np.float64).tolist(), strict=True):
        row = frame_row(f, b)
        if row is None:
            row = [0.0] * N_ROW
        else:
            row, count = normalise(row, f[kernels.E_SILENCE] == 0.0, mean, count, memory)
        rows.append(row)
    if not rows:
        return np.zeros((0, N_FEATURES))
    return np.array([frame_features(rows, i, reach) for i in range(len(rows))])


@dataclass(frozen=True)
class LabialModel:
    """Standardise → logistic regression → probability that the lips are closed.

    ``mean``, ``scale``, ``weights``: ``(N_FEATURES,)``; ``on``: a frame at least this
    likely closes (the first of a run to qualify) if its low-band ratio is at least
    ``low_min`` and it is not open by level;
    ``reopen``: a D4 closure less likely than this stays open; ``row_mean``
    ``(N_NORM,)``: the training speech's mean cues, where a stream's running mean starts.
    """

    mean: FloatArray
    scale: FloatArray
    weights: FloatArray
    bias: float
    on: float
    reopen: float
    low_min: float
    row_mean: FloatArray

    def __post_init__(self) -> None:
        for name in ("mean", "scale", "weights"):
            if np.shape(getattr(self, name)) != (N_FEATURES,):
                raise ValueError(
                    f"labial model: {name} has shape {np.shape(getattr(self, name))},"
                    f" expected ({N_FEATURES},)"
                )
        if np.shape(self.row_mean) != (N_NORM,):
            raise ValueError(f"labial model: row_mean has shape {np.shape(self.row_mean)}")
        if not (0.0 <= self.reopen <= self.on <= 1.0) or not 0.0 <= self.low_min <= 1.0:
            raise ValueError(f"labial model: need 0 <= reopen={self.reopen} <= on={self.on} <= 1")

        # the standardisation folded into the weights: logit = x · w / scale + bias − ...
        w = self.weights / self.scale
        object.__setattr__(self, "_w", w.tolist())
        object.__setattr__(self, "_b", float(self.bias - float((self.mean * w).sum())))
        # the same for the compiled stage (kernels.labial_push)
        record = np.zeros(1, MODEL)
        r = record[0]
        r["weights"], r["bias"] = self._w, self._b  # type: ignore[attr-defined]
        r["offsets"], r["history"], r["ranges"] = OFFSETS, HISTORY, _RANGES
        r["rel_min_db"], r["shape_min"] = REL_MIN_DB, SHAPE_MIN
        r["f1_min"], r["f1_max"] = F1_RANGE_HZ
        r["f1_missing"] = F1_MISSING_HZ
        record.flags.writeable = False
        object.__setattr__(self, "_record", record)

    @property
    def record(self) -> npt.NDArray[np.void]:
        """The model as ``kernels.labial_push`` reads it (:data:`MODEL`, read-only)."""
        out: npt.NDArray[np.void] = self._record  # type: ignore[attr-defined]
        return out

    def probability(self, x: Sequence[float]) -> float:
        """The probability for one frame's features ``x`` (``N_FEATURES`` floats)."""
        logit = sum(map(mul, x, self._w)) + self._b  # type: ignore[attr-defined]
        return 1.0 / (1.0 + math.exp(-min(50.0, max(-50.0, logit))))

    def to_json(self, meta: Mapping[str, Any] | None = None) -> dict[str, Any]:
        def r(a: FloatArray) -> list[float]:
            return [float(f"{x:.6g}") for x in np.asarray(a).ravel()]

        return {
            "version": MODEL_VERSION,
            "features": N_FEATURES,
            "offsets": list(OFFSETS),
            "history": HISTORY,
            "mean": r(self.mean),
            "scale": r(self.scale),
            "weights": r(self.weights),
            "bias": float(f"{self.bias:.6g}"),
            "on": self.on,
            "reopen": self.reopen,
            "low_min": self.low_min,
            "row_mean": r(self.row_mean),
            "norm": {"prior_24": NORM_PRIOR_24, "memory_24": NORM_MEMORY_24},
            "meta": dict(meta or {}),
        }

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> LabialModel:
        if d.get("version") != MODEL_VERSION:
            raise ValueError(f"labial model version={d.get('version')!r}, expected {MODEL_VERSION}")
        if (
            d.get("features") != N_FEATURES
            or tuple(d.get("offsets", ())) != OFFSETS
            or d.get("history") != HISTORY
            or d.get("norm") != {"prior_24": NORM_PRIOR_24, "memory_24": NORM_MEMORY_24}
        ):
            raise ValueError("labial model was trained for other features")

        def a(x: Any) -> FloatArray:
            return np.asarray(x, dtype=np.float64)

        return LabialModel(
            a(d["mean"]), a(d["scale"]), a(d["weights"]), float(d["bias"]),
            float(d["on"]), float(d["reopen"]), float(d["low_min"]), a(d["row_mean"]),
        )  # fmt: skip


@cache
def default_model() -> LabialModel:
    """The packaged model (``lipstream/data/labial_model.json``), loaded once."""
    res = resources.files(MODEL_PACKAGE).joinpath(*MODEL_RESOURCE)
    return LabialModel.from_json(json.loads(res.read_text(encoding="utf-8")))


class LabialStage:
    """Streaming :class:`LabialModel`: ``push`` each push's ELT fields and bands, then
    ``probabilities(upto, final)`` for the frames up to ``upto``.

    State: the normalised cues of frames ``t - HISTORY ..`` onwards (bounded by the
    history, the reach and how far pushes run ahead of the decisions) and the running
    mean of the cues.
    """

    def __init__(self, model: LabialModel, lookahead: Lookahead, fps: int) -> None:
        self.model = model
        self.reach = lookahead_reach(max(OFFSETS), lookahead)
        k = fps / PAPER_FPS
        self._mean = [float(v) for v in model.row_mean]
        self._count = NORM_PRIOR_24 * k
        self._memory = NORM_MEMORY_24 * k
        self._rows: list[list[float] | None] = []  # frames _first .. (None: no bands)
        self._first = 0
        self._next = 0  # the next frame whose probability is computed

    @property
    def held(self) -> int:
        """Frames whose cues are held (for tests of bounded state)."""
        return len(self._rows)

    @property
    def next(self) -> int:
        """The frame whose probability :meth:`probabilities` gives first."""
        return self._next

    def push(self, fields: FloatArray, bands: npt.NDArray[np.floating[Any]]) -> None:
        """Add consecutive ELT frames (their fields and bands, in order; frames without
        bands get no probability, NaN)."""
        if not len(fields):
            return
        b = np.asarray(bands, dtype=np.float64).reshape(len(fields), -1).tolist()
        for f, fb in zip(fields.tolist(), b, strict=True):
            row = frame_row(f, fb)
            if row is not None:
                speech = f[kernels.E_SILENCE] == 0.0
                row, self._count = normalise(row, speech, self._mean, self._count, self._memory)
            self._rows.append(row)

    def probabilities(self, upto: int, final: bool) -> FloatArray:
        """Probabilities of frames ``next .. upto`` (inclusive), in order; without
        ``final``, only of frames whose ``t + reach`` has been pushed."""
        end = self._first + len(self._rows)  # frames pushed so far
        last = end - 1 if final else end - 1 - self.reach
        upto = min(upto, last)
        if upto < self._next:
            return np.zeros(0)
        nan = [0.0] * N_ROW  # (a frame without bands: no deviation known)
        rows = [nan if r is None else r for r in self._rows]
        out = []
        for t in range(self._next, upto + 1):
            i = t - self._first
            if self._rows[i] is None:
                out.append(math.nan)
            else:
                out.append(self.model.probability(frame_features(rows, i, self.reach)))
        self._next = upto + 1
        keep = max(0, self._next - HISTORY - self._first)
        if keep:
            del self._rows[:keep]
            self._first += keep
        return np.array(out, dtype=np.float64)


_NO_FIELDS = np.zeros((0, kernels.ELT_FIELDS))
_NO_BANDS = np.zeros((0, N_BANDS))
_NOWHERE = np.zeros(0)


class CompiledLabialStage:
    """:class:`LabialStage` compiled (``kernels.labial_push``): the same probabilities,
    bit for bit (``tests/core/test_labial.py``), from a fixed-size state (:data:`STATE`,
    one record: the running mean and the cues of the last frames the features read).

    One call a push: :meth:`push` is ``LabialStage.push`` then
    ``LabialStage.probabilities`` up to the last frame pushed.  The key filter runs the
    same kernel on :attr:`state` inside its own call (``kernels.level_keys_labial``: one
    compiled call a push for D10 and D11), on record 0 for the frames and on record ``d``
    for sub-frame phase ``d`` (``subframes`` of them; :meth:`push` reads record 0 only).
    """

    def __init__(
        self, model: LabialModel, lookahead: Lookahead, fps: int, subframes: int = 0
    ) -> None:
        self.model = model
        self.reach = lookahead_reach(max(OFFSETS), lookahead)
        k = fps / PAPER_FPS
        #: the records the kernels update (``kernels.level_keys_labial`` takes them too):
        #: the frames', then one per sub-frame phase (:data:`SUBFRAMES`)
        self.state = np.zeros(1 + subframes, STATE)
        for s in self.state:
            s["reach"], s["memory"] = self.reach, NORM_MEMORY_24 * k
            s["count"], s["mean"] = NORM_PRIOR_24 * k, model.row_mean

    @property
    def next(self) -> int:
        """The frame whose probability :meth:`push` gives first."""
        return int(self.state[0]["next"])

    def push(
        self,
        fields: FloatArray,
        bands: npt.NDArray[np.floating[Any]],
        final: bool = False,
        dest: FloatArray | None = None,
        dest_first: int = 0,
    ) -> FloatArray:
        """Add consecutive ELT frames (their fields and bands, in order; none at the end
        of the stream) and return the probabilities of frames :attr:`next` .. the last
        whose ``t + reach`` has arrived (``final``: the last frame), NaN for a frame
        without bands.  With ``dest``, each frame ``k`` pushed or given a probability
        has it written to ``dest[k - dest_first]`` too (NaN until it is known)."""
        n = len(fields)
        if n:
            f = np.ascontiguousarray(fields, dtype=np.float64)
            b = np.ascontiguousarray(bands, dtype=np.float64).reshape(n, -1)
        else:
            f, b = _NO_FIELDS, _NO_BANDS
        out: FloatArray = kernels.labial_push(
            f,
            b,
            final,
            self.state[:1],
            self.model.record,
            _NOWHERE if dest is None else dest,
            dest_first,
        )
        return out

    def flush(self, dest: FloatArray | None = None, dest_first: int = 0) -> FloatArray:
        """The end of the stream: the probabilities of the frames not given yet."""
        return self.push(_NO_FIELDS, _NO_BANDS, True, dest, dest_first)
