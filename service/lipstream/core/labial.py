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

Each frame's cues (:func:`row_cues`, ``N_ROW`` numbers) are taken relative to the stream's
own running mean over its speech frames (:func:`normalise_rows`: a synthesiser, a voice or
a microphone is compared with itself, as the viseme cues are; the mean starts at the
training speech's, worth 0.4 s, and forgets in 8 s), kept for the 6 frames before ``t``,
and the stacked vector (:func:`features`) goes through a logistic regression whose
weights are data (``lipstream/data/labial_model.json``, trained by ``python -m
bench.closures train`` on the synthesiser families and natural recordings; MBROLA never).

The key filter uses it twice (``kernels.level_keys``): a frame that starts a run of
probability ``≥ on`` closes when most of its energy is below 400 Hz (``low_ratio ≥
low_min``: one closed frame per murmur or voiced stop, an [m] the power rule missed), and
a D4 closure whose probability is ``< reopen`` stays partly open (a t/k/n
closure is not shown as closed lips).  Pauses are unaffected.

Look-ahead and chunk invariance: ``p(t)`` reads frames ``t - 6 .. t + R`` with ``R =
min(1, look-ahead)`` (offline: 1); a frame past the last one stands for it only at the end
of the stream.  Every step is element-wise or a reduction along one row, so the
probabilities do not depend on how many frames a push brings.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

import numpy as np
import numpy.typing as npt

from lipstream.core import kernels
from lipstream.core.formants import N_BANDS, band_edges
from lipstream.core.params import PAPER_FPS

FloatArray = npt.NDArray[np.float64]

#: Frames before t whose maxima the drop cues compare against.
HISTORY = 6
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

MODEL_PACKAGE = "lipstream"
MODEL_RESOURCE = ("data", "labial_model.json")
MODEL_VERSION = 1


def _band_masks() -> dict[str, npt.NDArray[np.bool_]]:
    centre = band_edges()[1:-1]
    spans = {"low": LOW_HZ, "high": HIGH_HZ, "anti_m": ANTI_M_HZ, "anti_n": ANTI_N_HZ}
    return {k: (centre >= lo) & (centre < hi) for k, (lo, hi) in spans.items()}


_MASKS = _band_masks()
_MASK_LIST = (_MASKS["low"], _MASKS["high"], _MASKS["anti_m"], _MASKS["anti_n"])


def _db(x: float) -> float:
    return 10.0 * math.log10(x) if x > 0.0 else -math.inf


def row_cues(fields: FloatArray, bands: npt.NDArray[np.floating[Any]]) -> FloatArray:
    """Per-frame cues ``(n, N_ROW)`` of ELT frames: ``fields`` ``(n, kernels.ELT_FIELDS)``
    as ``EltStage.fields`` holds them, ``bands`` ``(n, N_BANDS)`` log10 band energies.

    The logarithms and powers are taken one frame at a time (numpy's vector loops may
    round a lane differently from their scalar tail, so a frame's cues would otherwise
    depend on where in a push it falls)."""
    n = len(fields)
    b = np.asarray(bands, dtype=np.float64).reshape(n, -1)[:, :N_BANDS]
    out = np.zeros((n, N_ROW))
    if not n:
        return out
    if b.shape[1] < N_BANDS:  # frames without bands (made by hand): no cues, no probability
        out[:] = np.nan
        return out
    sums = np.zeros((n, 4))
    with np.errstate(over="ignore", invalid="ignore"):
        for i in range(n):
            power = 10.0 ** b[i]
            for j, mask in enumerate(_MASK_LIST):
                sums[i, j] = _db(float(power[mask].sum()))
        pdb = fields[:, kernels.E_POWER_DB]
        rel = np.clip(pdb - fields[:, kernels.E_LEVEL_DB], REL_MIN_DB, 0.0)
        f1 = np.clip(np.nan_to_num(fields[:, kernels.E_F1], nan=F1_MISSING_HZ), *F1_RANGE_HZ)
        out[:, 0] = sums[:, 0] - sums[:, 1]
        out[:, 1] = sums[:, 2] - sums[:, 3]
        out[:, 2] = rel
        out[:, 3] = np.nan_to_num(fields[:, kernels.E_LOW_RATIO])
        out[:, 4] = np.nan_to_num(fields[:, kernels.E_VOICING])
        out[:, 5] = [math.log(v) for v in f1.tolist()]
        top = b.max(axis=1, keepdims=True)
        out[:, len(SCALARS) : len(SCALARS) + N_BANDS] = np.clip(b - top, SHAPE_MIN, 0.0)
        out[:, _HI] = sums[:, 1]
        out[:, _PDB] = pdb
    return out


def normalise_rows(
    rows: FloatArray,
    speech: npt.NDArray[np.bool_],
    mean: FloatArray,
    count: float,
    memory: float,
) -> tuple[FloatArray, FloatArray, float]:
    """Each row's first :data:`N_NORM` cues minus the running mean *before* it (the mean
    over earlier speech frames, starting at ``mean`` worth ``count`` frames, forgetting
    with ``memory``); a speech frame then moves the mean.  Returns the normalised rows and
    the mean and count after them (for the next call: the same floats however the frames
    are split)."""
    out = rows.copy()
    m = np.array(mean, dtype=np.float64)
    c = float(count)
    for i in range(len(rows)):  # a recursion over frames: one small vector step each
        x = rows[i, :N_NORM]
        out[i, :N_NORM] = x - m
        if speech[i] and np.isfinite(x).all():
            c = min(c + 1.0, memory)
            m = m + (x - m) / c
    return out, m, c


def features(rows: FloatArray, first: int, ts: npt.NDArray[np.int64], reach: int) -> FloatArray:
    """Stacked features ``(len(ts), N_FEATURES)`` of frames ``ts``, from the per-frame cues
    ``rows`` of frames ``first .. first + len(rows) - 1``: the cues of ``t + o`` for ``o`` in
    :data:`OFFSETS` (future offsets cut to ``reach``; indices clamped to the rows held),
    then the drops of the energy above 1 kHz and of the power from their maxima over
    ``t - HISTORY .. t - 1``.  Non-finite values become 0."""
    last = first + len(rows) - 1
    cols = []
    per = len(SCALARS) + N_BANDS
    for o in OFFSETS:
        idx = np.clip(ts + min(o, reach), first, last) - first
        cols.append(rows[idx, :per])
    back = np.stack([np.clip(ts - k, first, last) - first for k in range(1, HISTORY + 1)])
    with np.errstate(invalid="ignore"):
        here = np.clip(ts, first, last) - first
        drop_hi = rows[back, _HI].max(axis=0) - rows[here, _HI]
        drop_p = rows[back, _PDB].max(axis=0) - rows[here, _PDB]
    out = np.concatenate([*cols, drop_hi[:, None], drop_p[:, None]], axis=1)
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)


@dataclass(frozen=True)
class LabialModel:
    """Standardise → logistic regression → probability that the lips are closed.

    ``mean``, ``scale``, ``weights``: ``(N_FEATURES,)``; ``on``: a run of frames at least
    this likely closes (its first frame) if its low-band ratio is at least ``low_min``;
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

    def probability(self, x: FloatArray) -> FloatArray:
        """``(n,)`` probabilities for features ``x`` ``(n, N_FEATURES)`` (row by row: the
        same floats however many rows)."""
        z = (x - self.mean) / self.scale
        logit = (z * self.weights).sum(axis=1) + self.bias
        # (math.exp per frame: the same float wherever the frame falls in a push)
        lg = np.clip(logit, -50.0, 50.0).tolist()
        return np.array([1.0 / (1.0 + math.exp(-v)) for v in lg], dtype=np.float64)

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

    State: the per-frame cues of frames ``t - HISTORY ..`` onwards (bounded by the history,
    the reach and how far pushes run ahead of the decisions).
    """

    def __init__(self, model: LabialModel, lookahead: int | None, fps: int) -> None:
        self.model = model
        self.reach = 1 if lookahead is None else min(1, max(0, lookahead))
        k = fps / PAPER_FPS
        self._mean = np.array(model.row_mean, dtype=np.float64)
        self._count = NORM_PRIOR_24 * k
        self._memory = NORM_MEMORY_24 * k
        self._rows = np.zeros((0, N_ROW))
        self._first = 0  # frame index of _rows[0]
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
        if len(fields):
            speech = fields[:, kernels.E_SILENCE] == 0.0
            rows, self._mean, self._count = normalise_rows(
                row_cues(fields, bands), speech, self._mean, self._count, self._memory
            )
            self._rows = np.concatenate((self._rows, rows))

    def probabilities(self, upto: int, final: bool) -> FloatArray:
        """Probabilities of frames ``next .. upto`` (inclusive), in order; without
        ``final``, only of frames whose ``t + reach`` has been pushed."""
        end = self._first + len(self._rows)  # frames pushed so far
        last = end - 1 if final else end - 1 - self.reach
        upto = min(upto, last)
        if upto < self._next:
            return np.zeros(0)
        ts = np.arange(self._next, upto + 1, dtype=np.int64)
        p = self.model.probability(features(self._rows, self._first, ts, self.reach))
        p[~np.isfinite(self._rows[ts - self._first, len(SCALARS)])] = np.nan  # no bands
        self._next = upto + 1
        keep = max(0, self._next - HISTORY - self._first)
        if keep:
            self._rows = self._rows[keep:]
            self._first += keep
        return p
