"""The eight lip-shape classes of Loh & Shaharuddin (Fig. 17; docs/METHOD.md), from audio.

Theory of operation
-------------------
Each output frame gets one of :data:`CLASSES`: the paper's eight shapes plus ``silent``.
There is no recogniser and no per-language model.  Every ELT frame
(:class:`~lipstream.core.lipheight.EltFrame`) is turned into a short vector of cues the
core already computes (:func:`frame_cues`):

* power relative to the speech level and to the noise floor (dB / 20);
* log F1 and log F2, raw and relative to the speaker's running vowel means
  (:class:`SpeakerNorm`, an average over vowel frames that forgets in ~4 s), so a
  female /u/ and a male /u/ look alike;
* pitch (log, relative to the speaker's running mean), voicing, low/high band ratios;
* the frame's closure / silence flags and Table 1 period;
* the 18 mel band energies as a spectral *shape* (dB below the loudest band), which
  separates s/z (energy above 4 kHz), ʃ/ʒ (2–4 kHz) and f/v (weak and flat).

Then the whole vector is normalised to the stream (:class:`CueNorm`): every cue becomes a
z-score of its running mean and variance over the stream's speech frames, which start at
the training speech's statistics worth ~0.4 s and forget in ~8 s.  A child, a deep voice, a
hoarse one or a dull microphone is thus scored against itself within its first second,
which is what lets a model trained on other voices read it (bench/RESULTS.md, "Speaker
normalisation (CueNorm)").

The normalised cues of the frames ``t + o`` for ``o`` in :data:`CONTEXT_24` (offsets at
24 fps, scaled to the stream's fps) are stacked with the key image and lip height of
frame ``t`` and classified by a small product of experts (:class:`VisemeModel`: tiny
one-hidden-layer MLPs, one per synthesiser family, one on the natural recordings, one on
all of them, whose log-probabilities are averaged; weights in
``lipstream/data/viseme_model.json``, trained by ``python -m training.visemes``; its
JSON records what each expert was trained on).

Look-ahead and chunk invariance: label(t) uses only frames with index ≤ t + R, where
R = min(look-ahead, the model's largest future offset); the speaker averages and the
cue statistics are advanced lazily, in index order, to exactly t + R.  So the label of
frame t depends on frames 0 .. t + R alone, however far :meth:`VisemeStage.observe` has
run ahead.
At the end of the stream missing future frames are replaced by the last one.

Consistency with the key image (:data:`KEY_RULES`): a frame the filter closed because
the voice is at the noise floor (key 0 with the frame's ``silence`` flag) is ``closed`` or
``silent`` (whichever the model finds likelier); a ``closed``/``silent`` guess on a frame
the filter shows open (key 2) takes the model's best open class instead.  The same rule
for the D4 ``closure`` flag exists (``closure_key0``) but is off by default: see
:data:`KEY_RULES`.
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from typing import Any

import numpy as np
import numpy.typing as npt

from lipstream.core import kernels
from lipstream.core.formants import N_BANDS
from lipstream.core.lipheight import EltFrame, Period
from lipstream.core.params import PAPER_FPS, Lookahead, Params, lookahead_reach
from lipstream.core.sets import VISEMES

FloatArray = npt.NDArray[np.float64]

#: Fig. 17 of Loh & Shaharuddin, columns A–H, then ``silent``.  The output vocabulary.
CLASSES: tuple[str, ...] = VISEMES
CLOSED = "closed"
SILENT = "silent"
#: Classes whose mouth is visibly open (a key-2 frame is never shown ``closed``).
OPEN_CLASSES: frozenset[str] = frozenset(CLASSES) - {CLOSED, SILENT}
#: Their indices in CLASSES, in CLASSES order.
OPEN_INDICES: tuple[int, ...] = tuple(i for i, c in enumerate(CLASSES) if c in OPEN_CLASSES)

#: Context of the classifier: offsets (output frames at 24 fps) around frame t.
#: The last (largest) offset is the future the model wants; it is cut to the look-ahead.
CONTEXT_24: tuple[int, ...] = (-3, -2, -1, 0, 1)

# Cue scaling (all cues are brought to roughly unit range before standardisation).
DB_SCALE = 20.0  # dB per unit
REL_LEVEL_MIN_DB = -60.0  # power below the speech level, clipped
OVER_FLOOR_MAX_DB = 80.0  # power above the noise floor, clipped
BAND_SHAPE_MIN = -6.0  # log10 units (60 dB) below the loudest band, clipped
BAND_SHAPE_SCALE = 3.0
BAND_REL_MAX = 4.0  # log10 units (40 dB) from the speaker's mean spectrum, clipped
#: Reference formants / pitch (Hz) for the raw log cues (paper 000 §3.1 male centre).
REF_F1_HZ, REF_F2_HZ, REF_F0_HZ = 500.0, 1450.0, 150.0

# Speaker normalisation: running means over vowel frames, with a prior worth
# SPEAKER_PRIOR_FRAMES frames, forgetting with a memory of SPEAKER_MEMORY_FRAMES.
SPEAKER_PRIOR_FRAMES = 20.0
SPEAKER_MEMORY_FRAMES = 100.0  # ~4 s of vowels at 24 fps

#: Key-image consistency switches. ``closure_key0`` (key 0 with the D4 closure flag →
#: closed/silent) is off: that flag is set on about half of all frames (n, l, t, k closures
#: and dips too), so forcing it labels open lips closed; ``silence_key0`` and ``open_key2``
#: cost no held-out accuracy. (Measured when the rules were made, in the history of
#: bench/RESULTS.md at 3c2c2ef; not among its current tables.)
KEY_RULES: dict[str, bool] = {"closure_key0": False, "silence_key0": True, "open_key2": True}

# Cue normalisation (CueNorm): every cue as a z-score of the stream's running statistics
# over its speech frames, starting from the training speech's statistics (the model's
# cue_mean / cue_var) worth CUE_NORM_PRIOR_24 frames, forgetting with a memory of
# CUE_NORM_MEMORY_24 frames (both at 24 fps: ~0.4 s and ~8 s).
CUE_NORM_PRIOR_24 = 10.0
CUE_NORM_MEMORY_24 = 200.0
#: A stream's variance of a cue is taken as at least this share of the training speech's
#: (a monotone voice or a steady channel does not blow its small jitter up).
CUE_VAR_FLOOR_SHARE = 0.1
CUE_VAR_MIN = 0.01  # and at least this (cues are of unit range; flags constant in speech)

MODEL_PACKAGE = "lipstream"
MODEL_RESOURCE = ("data", "viseme_model.json")
MODEL_VERSION = 4

#: Names of the per-frame cues, in :func:`frame_cues` order.
CUE_NAMES: tuple[str, ...] = (
    "rel_level",
    "over_floor",
    "has_formants",
    "lf1",
    "lf2",
    "lf1_norm",
    "lf2_norm",
    "low_ratio",
    "high_ratio",
    "voicing",
    "has_f0",
    "lf0_norm",
    "closure",
    "silence",
    "vowel",
    "consonant",
    "voiceless",
    "band_top",
    *(f"band{b:02d}" for b in range(N_BANDS)),
    *(f"band{b:02d}_norm" for b in range(N_BANDS)),
)
N_CUES = len(CUE_NAMES)
#: Extra inputs of the decided frame t only.
EXTRA_NAMES: tuple[str, ...] = ("key0", "key1", "key2", "lip")


@dataclass(slots=True)
class SpeakerNorm:
    """Running means (natural log) of F1, F2 and F0 over the speaker's vowel frames."""

    lf1: float = math.log(REF_F1_HZ)
    lf2: float = math.log(REF_F2_HZ)
    lf0: float = math.log(REF_F0_HZ)
    n_formant: float = SPEAKER_PRIOR_FRAMES
    n_pitch: float = SPEAKER_PRIOR_FRAMES
    #: running mean of the band vector over speech frames (channel / voice colour),
    #: ``(N_BANDS,)`` log10 units; empty until the first speech frame.
    bands: FloatArray = field(default_factory=lambda: np.zeros(0))
    n_bands: float = 0.0

    def update(self, ef: EltFrame) -> None:
        """Fold in frame ``ef`` if it is a vowel frame (Table 1) with formants/pitch."""
        if ef.silence:
            return
        if len(ef.bands) and ef.period != Period.VOICELESS:
            b = np.asarray(ef.bands, dtype=np.float64)
            if self.bands.size != b.size:
                self.bands, self.n_bands = b.copy(), 1.0
            else:
                self.n_bands = min(self.n_bands + 1.0, SPEAKER_MEMORY_FRAMES)
                self.bands = self.bands + (b - self.bands) / self.n_bands
        if ef.period != Period.VOWEL:
            return
        if math.isfinite(ef.f1) and math.isfinite(ef.f2) and ef.f1 > 0 and ef.f2 > 0:
            self.n_formant = min(self.n_formant + 1.0, SPEAKER_MEMORY_FRAMES)
            w = 1.0 / self.n_formant
            self.lf1 += w * (math.log(ef.f1) - self.lf1)
            self.lf2 += w * (math.log(ef.f2) - self.lf2)
        if math.isfinite(ef.f0) and ef.f0 > 0:
            self.n_pitch = min(self.n_pitch + 1.0, SPEAKER_MEMORY_FRAMES)
            self.lf0 += (math.log(ef.f0) - self.lf0) / self.n_pitch


class CueNorm:
    """Running speaker/channel normalisation of whole cue vectors (``kernels.cue_z``).

    Each frame's cues become z-scores of the stream's own statistics so far: a running
    mean and variance per cue over its speech frames (not flagged ``silence``), which start
    at the training speech's (``mean``, ``var``) worth ``prior`` frames and forget with a
    memory of ``memory`` frames.  A child, a deep voice, a hoarse one or a dull microphone
    is thus scored against itself after a fraction of a second.  Frames must come in order;
    the result for a frame depends on that frame and the ones before it only.
    """

    def __init__(self, mean: FloatArray, var: FloatArray, prior: float, memory: float) -> None:
        self.mean = np.array(mean, dtype=np.float64)
        self.var = np.array(var, dtype=np.float64)
        self.count = np.array([float(prior)])
        self.floor = np.maximum(CUE_VAR_FLOOR_SHARE * self.var, CUE_VAR_MIN)
        self._consts = np.zeros(kernels.Z_CONSTS)
        self._consts[kernels.Z_MEMORY] = max(float(memory), 1.0)

    @staticmethod
    def at_fps(mean: FloatArray, var: FloatArray, fps: int) -> CueNorm:
        """The normaliser of a stream at ``fps`` starting from (``mean``, ``var``): the
        prior and memory of :data:`CUE_NORM_PRIOR_24` / :data:`CUE_NORM_MEMORY_24` frames
        at 24 fps, scaled to ``fps``."""
        k = fps / PAPER_FPS
        return CueNorm(mean, var, CUE_NORM_PRIOR_24 * k, CUE_NORM_MEMORY_24 * k)

    @staticmethod
    def for_model(model: VisemeModel, fps: int) -> CueNorm | None:
        """The normaliser ``model`` was trained with at ``fps`` (None: raw cues)."""
        if model.cue_mean is None or model.cue_var is None:
            return None
        return CueNorm.at_fps(model.cue_mean, model.cue_var, fps)

    def push(self, raw: FloatArray, speech: npt.NDArray[np.bool_]) -> FloatArray:
        """z-scores ``(n, N_CUES)`` of ``n`` consecutive frames' cues ``raw``."""
        out: FloatArray = kernels.cue_z(
            np.ascontiguousarray(raw, dtype=np.float64),
            np.asarray(speech, dtype=np.bool_),
            self.mean,
            self.var,
            self.count,
            self.floor,
            self._consts,
        )
        return out


def frame_cues(ef: EltFrame, norm: SpeakerNorm) -> FloatArray:
    """The cue vector of one ELT frame, shape ``(N_CUES,)``, float64, order :data:`CUE_NAMES`.

    ``norm`` is the speaker state *at* this frame (already updated with it).
    """
    v = np.zeros(N_CUES)
    v[0] = min(0.0, max(REL_LEVEL_MIN_DB, ef.power_db - ef.level_db)) / DB_SCALE
    v[1] = min(OVER_FLOOR_MAX_DB, max(0.0, ef.power_db - ef.floor_db)) / DB_SCALE
    if math.isfinite(ef.f1) and math.isfinite(ef.f2) and ef.f1 > 0 and ef.f2 > 0:
        l1, l2 = math.log(ef.f1), math.log(ef.f2)
        v[2] = 1.0
        v[3] = l1 - math.log(REF_F1_HZ)
        v[4] = l2 - math.log(REF_F2_HZ)
        v[5] = l1 - norm.lf1
        v[6] = l2 - norm.lf2
    v[7] = ef.low_ratio if math.isfinite(ef.low_ratio) else 0.0
    v[8] = ef.high_ratio if math.isfinite(ef.high_ratio) else 0.0
    v[9] = ef.voicing if math.isfinite(ef.voicing) else 0.0
    if math.isfinite(ef.f0) and ef.f0 > 0:
        v[10] = 1.0
        v[11] = math.log(ef.f0) - norm.lf0
    v[12] = float(ef.closure)
    v[13] = float(ef.silence)
    v[14] = float(ef.period == Period.VOWEL)
    v[15] = float(ef.period == Period.CONSONANT)
    v[16] = float(ef.period == Period.VOICELESS)
    if len(ef.bands):
        b = np.asarray(ef.bands, dtype=np.float64)
        top = float(b.max())
        v[17] = (10.0 * top - ef.level_db) / DB_SCALE
        n = min(b.size, N_BANDS)
        # (np.minimum/np.maximum: what np.clip computes, without its per-call overhead)
        v[18 : 18 + n] = np.minimum(np.maximum(b[:n] - top, BAND_SHAPE_MIN), 0.0) / BAND_SHAPE_SCALE
        if norm.bands.size == b.size:
            rel = b[:n] - norm.bands[:n]
            v[18 + N_BANDS : 18 + N_BANDS + n] = (
                np.minimum(np.maximum(rel, -BAND_REL_MAX), BAND_REL_MAX) / BAND_SHAPE_SCALE
            )
    return v


def _cue_rows(run: Sequence[EltFrame]) -> tuple[FloatArray, FloatArray]:
    """kernels.viseme_cues's per-frame input of frames ``run``: their V_* columns
    (closure, silence and period as 0/1 and 0/1/2) and their bands as float64 (n, B)."""
    fields = np.array(
        [
            (
                e.power_db,
                e.level_db,
                e.floor_db,
                e.f1,
                e.f2,
                e.low_ratio,
                e.high_ratio,
                e.voicing,
                e.f0,
                e.closure,
                e.silence,
                e.period,
            )
            for e in run
        ],
        dtype=np.float64,
    )
    if len(run) == 1:  # (the common case, at a fraction of np.array's cost)
        return fields, np.asarray(run[0].bands, dtype=np.float64).reshape(1, -1)
    return fields, np.array([e.bands for e in run], dtype=np.float64).reshape(len(run), -1)


#: Stands in for a CueNorm when the model reads raw cues (its arrays are not read then).
_NO_NORM = CueNorm(np.zeros(N_CUES), np.ones(N_CUES), 1.0, 1.0)
_CUE_CONSTS = np.zeros(kernels.VISEME_CONSTS)
_CUE_CONSTS[kernels.K_REL_LEVEL_MIN] = REL_LEVEL_MIN_DB
_CUE_CONSTS[kernels.K_DB_SCALE] = DB_SCALE
_CUE_CONSTS[kernels.K_OVER_FLOOR_MAX] = OVER_FLOOR_MAX_DB
_CUE_CONSTS[kernels.K_LOG_REF_F1] = math.log(REF_F1_HZ)
_CUE_CONSTS[kernels.K_LOG_REF_F2] = math.log(REF_F2_HZ)
_CUE_CONSTS[kernels.K_BAND_SHAPE_MIN] = BAND_SHAPE_MIN
_CUE_CONSTS[kernels.K_BAND_SHAPE_SCALE] = BAND_SHAPE_SCALE
_CUE_CONSTS[kernels.K_BAND_REL_MAX] = BAND_REL_MAX
_CUE_CONSTS[kernels.K_MEMORY] = SPEAKER_MEMORY_FRAMES


def context(
    context_24: Sequence[int], fps: int, lookahead: Lookahead
) -> tuple[tuple[int, ...], int]:
    """The model's frame offsets at ``fps`` (from its offsets at 24 fps) and its reach:
    how many frames past t a label may read (the largest offset, cut to the look-ahead;
    ``OFFLINE``: the largest offset)."""
    # One offset per offset of the model, in its order, even where two round to the same
    # frame (12 and 15 fps): the model reads len(context_24) cue vectors.
    offsets = tuple(round(o * fps / PAPER_FPS) for o in context_24)
    future = max(0, max(offsets))
    return offsets, lookahead_reach(future, lookahead)


def model_input(
    cues: FloatArray,
    first: int,
    ts: npt.NDArray[np.int64],
    offsets: Sequence[int],
    reach: int,
    keys: npt.NDArray[np.int64],
    lips: FloatArray,
) -> FloatArray:
    """The model inputs of decided frames ``ts`` ``(n,)``: the cues of frames ``t + o``
    (clamped to the frames held and to ``t + reach``) stacked with the key (one-hot) and
    lip height (NaN: 0) of ``t``.

    ``cues`` ``(m, N_CUES)`` holds the cue vectors of frames ``first .. first + m - 1``.
    Returns shape ``(n, len(offsets) · N_CUES + 4)``.
    """
    out: FloatArray = kernels.viseme_inputs(
        np.ascontiguousarray(cues, dtype=np.float64),
        int(first),
        np.asarray(ts, dtype=np.int64),
        np.asarray(offsets, dtype=np.int64),
        int(reach),
        np.asarray(keys, dtype=np.int64),
        np.asarray(lips, dtype=np.float64),
    )
    return out


# ------------------------------------------------------------------------ the model
@dataclass(frozen=True)
class VisemeModel:
    """Standardise → E experts, each dense(tanh) → dense → log-softmax over :data:`CLASSES`
    → per class, the mean of the log-probabilities of the experts that saw the class in
    training (a product of experts; an expert has no say on a class it never saw).

    Each expert is a one-hidden-layer MLP trained on another part of the training speech
    (one synthesiser family, the natural recordings, or all of it); averaging their
    log-probabilities scored higher on every held-out family than the one all-data model
    alone (bench/RESULTS.md, "A product of experts, distilled").  ``mean``/``scale``:
    ``(d,)``, shared; ``w1``: ``(d, E·h)``, the experts' hidden layers side by side;
    ``b1``: ``(E·h,)``; ``w2``: ``(E, h, 9)``; ``b2``: ``(E, 9)``; ``seen``: ``(E, 9)``
    bool; ``log_prior``: ``(9,)`` added to the result (0 = as trained); ``experts``: what
    each expert was trained on.
    """

    mean: FloatArray
    scale: FloatArray
    w1: FloatArray
    b1: FloatArray
    w2: FloatArray
    b2: FloatArray
    log_prior: FloatArray
    context_24: tuple[int, ...] = CONTEXT_24
    #: the training speech's mean and variance of each cue (N_CUES,): CueNorm's start
    #: (None: the model reads raw cues)
    cue_mean: FloatArray | None = None
    cue_var: FloatArray | None = None
    experts: tuple[str, ...] = ("all",)
    seen: npt.NDArray[np.bool_] | None = None  # None: every expert saw every class
    #: the mouth-form head (D12): a tanh layer ``form_w1`` ``(d, k)`` + ``form_b1`` on the
    #: same standardised inputs, then ``form_w2`` ``(k,)`` + ``form_b2``, times
    #: ``form_gain``, clipped to −1 … +1 (None: no heard form; the class table's is used)
    form_w1: FloatArray | None = None
    form_b1: FloatArray | None = None
    form_w2: FloatArray | None = None
    form_b2: float = 0.0
    form_gain: float = 1.0

    def __post_init__(self) -> None:
        e, h, c = self.w2.shape
        seen = np.ones((e, c), dtype=bool) if self.seen is None else np.asarray(self.seen, bool)
        if (
            self.w1.shape != (self.mean.shape[0], e * h)
            or self.b1.shape != (e * h,)
            or self.b2.shape != (e, c)
            or seen.shape != (e, c)
            or len(self.experts) != e
        ):
            raise ValueError(
                f"viseme model: inconsistent shapes w1={self.w1.shape} b1={self.b1.shape} "
                f"w2={self.w2.shape} b2={self.b2.shape} seen={seen.shape} "
                f"experts={len(self.experts)}"
            )
        object.__setattr__(self, "seen", seen)
        # The experts in a few matrix products (few numpy calls for the one or two frames
        # of a streaming push): their output layers side by side (block-diagonal), and
        # the mean over the experts that saw each class as a weight matrix.
        w2 = np.zeros((e * h, e * c))
        for k in range(e):
            w2[k * h : (k + 1) * h, k * c : (k + 1) * c] = self.w2[k]
        # (a class no expert saw, absent from the training speech: all of them, each
        # scoring it as unlikely as it was trained to)
        votes = seen | ~seen.any(axis=0)
        share = votes / votes.sum(axis=0)  # (e, c): expert k's weight in class c's mean
        avg = np.zeros((e * c, c))
        for k in range(e):
            avg[k * c : (k + 1) * c] = np.diag(share[k])
        object.__setattr__(self, "_fold", (w2, self.b2.ravel(), avg, share))
        # The form head's hidden layer beside the experts' (one matrix product for both).
        w1, b1 = self.w1, self.b1
        if self.form_w1 is not None:
            if (
                self.form_b1 is None
                or self.form_w2 is None
                or self.form_w1.shape[0] != self.w1.shape[0]
                or self.form_b1.shape != (self.form_w1.shape[1],)
                or self.form_w2.shape != (self.form_w1.shape[1],)
            ):
                raise ValueError("viseme model: inconsistent shapes of the form head")
            w1 = np.concatenate((self.w1, self.form_w1), axis=1)
            b1 = np.concatenate((self.b1, self.form_b1))
        object.__setattr__(self, "_hidden", (np.ascontiguousarray(w1), b1))

    def logits(self, x: FloatArray) -> FloatArray:
        """Class scores (mean log-probabilities) for inputs ``x`` ``(n, d)`` → ``(n, 9)``."""
        out: FloatArray = self.combine((x - self.mean) / self.scale) + self.log_prior
        return out

    def combine(self, z: FloatArray) -> FloatArray:
        """The experts' mean log-probabilities ``(n, 9)`` for standardised inputs ``z``
        ``(n, d)``, before ``log_prior``: :meth:`logits` but for its first and last step
        (VisemeStage standardises in a kernel and adds the prior with its key rules).
        With one expert (the served model), its logits: they differ from its
        log-probabilities by a constant per frame, so every class choice is the same."""
        return self.combine_with_form(z)[0]

    @property
    def has_form(self) -> bool:
        """Whether the model hears the mouth form (a form head)."""
        return self.form_w1 is not None

    def combine_with_form(self, z: FloatArray) -> tuple[FloatArray, FloatArray]:
        """:meth:`combine` and the mouth form ``(n,)`` (−1 rounded … +1 spread; NaN
        without a form head) of standardised inputs ``z``, from one hidden-layer product."""
        scores, form = self.combine_with_raw_form(z)
        if self.form_w2 is not None:
            form += self.form_b2
            form *= self.form_gain
            np.clip(form, -1.0, 1.0, out=form)
        return scores, form

    def combine_with_raw_form(self, z: FloatArray) -> tuple[FloatArray, FloatArray]:
        """:meth:`combine_with_form` but for the form head's last steps (its bias, gain
        and clip, which ``kernels.viseme_labels`` takes in a streaming push): the form
        head's output layer product ``(n,)`` (NaN without a head)."""
        w2, b2, avg, share = self._fold  # type: ignore[attr-defined]
        w1, b1 = self._hidden  # type: ignore[attr-defined]
        e, h, c = self.w2.shape
        both = z @ w1
        np.add(both, b1, out=both)
        np.tanh(both, out=both)
        hidden = both[:, : e * h]
        if self.form_w2 is not None:
            form: FloatArray = both[:, e * h :] @ self.form_w2
        else:
            form = np.full(len(z), np.nan)
        return self._scores(hidden, e, c, w2, b2, avg, share), form

    def _scores(
        self,
        hidden: FloatArray,
        e: int,
        c: int,
        w2: FloatArray,
        b2: FloatArray,
        avg: FloatArray,
        share: FloatArray,
    ) -> FloatArray:
        if e == 1:  # one expert (the served model): its logits, the same up to a constant
            one: FloatArray = hidden @ self.w2[0]
            np.add(one, self.b2[0], out=one)
            return one
        lg = hidden @ w2 + b2  # (n, e·c): each expert's logits
        # (tanh-bounded hidden units and int8 weights: exp cannot overflow here)
        lse = np.log(np.exp(lg).reshape(len(hidden), e, c).sum(axis=2))  # (n, e)
        out: FloatArray = lg @ avg - lse @ share
        return out

    # --- JSON form: int8-quantised weight matrices (per expert), base64 -----------
    def to_json(self, meta: Mapping[str, Any] | None = None) -> dict[str, Any]:
        def q(a: FloatArray) -> dict[str, Any]:
            s = float(np.abs(a).max()) / 127.0 or 1.0
            data = np.clip(np.rint(a / s), -127, 127).astype(np.int8)
            return {
                "shape": list(a.shape),
                "scale": s,
                "int8": base64.b64encode(data.tobytes()).decode(),
            }

        def r(a: FloatArray) -> list[float]:
            return [float(f"{x:.5g}") for x in np.asarray(a).ravel()]

        h = self.w2.shape[1]
        seen = self.seen if self.seen is not None else np.ones(self.b2.shape, dtype=bool)
        experts = [
            {
                "trained_on": name,
                "w1": q(self.w1[:, k * h : (k + 1) * h]),
                "b1": r(self.b1[k * h : (k + 1) * h]),
                "w2": q(self.w2[k]),
                "b2": r(self.b2[k]),
                "classes_seen": [cl for cl, ok in zip(CLASSES, seen[k], strict=True) if ok],
            }
            for k, name in enumerate(self.experts)
        ]
        return {
            "version": MODEL_VERSION,
            "classes": list(CLASSES),
            "cues": list(CUE_NAMES),
            "extra": list(EXTRA_NAMES),
            "context_24": list(self.context_24),
            "mean": r(self.mean),
            "scale": r(self.scale),
            "experts": experts,
            "log_prior": r(self.log_prior),
            "cue_mean": None if self.cue_mean is None else r(self.cue_mean),
            "cue_var": None if self.cue_var is None else r(self.cue_var),
            "cue_norm": {"prior_24": CUE_NORM_PRIOR_24, "memory_24": CUE_NORM_MEMORY_24},
            "form": None
            if self.form_w1 is None or self.form_b1 is None or self.form_w2 is None
            else {
                "w1": q(self.form_w1),
                "b1": r(self.form_b1),
                "w2": r(self.form_w2),
                "b2": float(f"{self.form_b2:.5g}"),
                "gain": self.form_gain,
            },
            "meta": dict(meta or {}),
        }

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> VisemeModel:
        """Inverse of :meth:`to_json`; checks version, classes, cue names and the cue
        normalisation it was trained with."""
        if d.get("version") != MODEL_VERSION:
            raise ValueError(f"viseme model version={d.get('version')!r}, expected {MODEL_VERSION}")
        if tuple(d["classes"]) != CLASSES or tuple(d["cues"]) != CUE_NAMES:
            raise ValueError("viseme model was trained for other classes or cues")
        norm = {"prior_24": CUE_NORM_PRIOR_24, "memory_24": CUE_NORM_MEMORY_24}
        if d.get("cue_norm") != norm:
            raise ValueError(f"viseme model cue_norm={d.get('cue_norm')!r}, expected {norm}")
        if not d.get("experts"):
            raise ValueError("viseme model has no experts")

        def dq(m: Mapping[str, Any]) -> FloatArray:
            raw = np.frombuffer(base64.b64decode(m["int8"]), dtype=np.int8).astype(np.float64)
            return raw.reshape(tuple(m["shape"])) * float(m["scale"])

        def a(x: Sequence[float]) -> FloatArray:
            return np.asarray(x, dtype=np.float64)

        ex = d["experts"]
        fm = d.get("form")
        return VisemeModel(
            mean=a(d["mean"]),
            scale=a(d["scale"]),
            w1=np.concatenate([dq(e["w1"]) for e in ex], axis=1),
            b1=np.concatenate([a(e["b1"]) for e in ex]),
            w2=np.stack([dq(e["w2"]) for e in ex]),
            b2=np.stack([a(e["b2"]) for e in ex]),
            log_prior=a(d["log_prior"]),
            context_24=tuple(int(o) for o in d["context_24"]),
            cue_mean=None if d["cue_mean"] is None else a(d["cue_mean"]),
            cue_var=None if d["cue_var"] is None else a(d["cue_var"]),
            experts=tuple(str(e["trained_on"]) for e in ex),
            seen=np.array([[cl in e["classes_seen"] for cl in CLASSES] for e in ex]),
            form_w1=None if fm is None else dq(fm["w1"]),
            form_b1=None if fm is None else a(fm["b1"]),
            form_w2=None if fm is None else a(fm["w2"]),
            form_b2=0.0 if fm is None else float(fm["b2"]),
            form_gain=1.0 if fm is None else float(fm["gain"]),
        )


@cache
def default_model() -> VisemeModel:
    """The packaged model (``lipstream/data/viseme_model.json``), loaded once."""
    res = resources.files(MODEL_PACKAGE).joinpath(*MODEL_RESOURCE)
    return VisemeModel.from_json(json.loads(res.read_text(encoding="utf-8")))


def apply_key_rules(scores: FloatArray, ef: EltFrame, key: int, rules: Mapping[str, bool]) -> str:
    """The class for one frame from its scores ``(9,)``, consistent with the key image."""
    return apply_key_rules_many(
        scores[None, :],
        np.array([ef.closure]),
        np.array([ef.silence]),
        np.array([key]),
        rules,
    )[0]


_IC, _ISL = CLASSES.index(CLOSED), CLASSES.index(SILENT)
_IS_OPEN = np.isin(np.arange(len(CLASSES)), np.array(OPEN_INDICES))


def apply_key_rules_many(
    scores: FloatArray,
    closure: npt.NDArray[np.bool_],
    silence: npt.NDArray[np.bool_],
    keys: npt.NDArray[np.int64],
    rules: Mapping[str, bool],
) -> list[str]:
    """:func:`apply_key_rules` for ``n`` frames at once: scores ``(n, 9)``, the frames'
    closure and silence flags and key images ``(n,)``.

    Per frame: the best class (the first of equal maxima); a key-0 frame the rules flag
    (the silence flag with ``silence_key0``, the closure flag with ``closure_key0``) is
    ``closed`` or ``silent``, whichever scores higher (``closed`` on a tie); a key-2 frame
    never shows a closed class with ``open_key2`` (the best open class instead).
    """
    best = kernels.viseme_rules(
        np.ascontiguousarray(scores, dtype=np.float64),
        np.asarray(closure, dtype=np.bool_),
        np.asarray(silence, dtype=np.bool_),
        np.asarray(keys, dtype=np.int64),
        *_rule_args(rules),
    )
    return [CLASSES[i] for i in best.tolist()]


def _rule_args(
    rules: Mapping[str, bool],
) -> tuple[npt.NDArray[np.bool_], int, int, bool, bool, bool]:
    """The key-rule arguments of kernels.viseme_rules and viseme_labels."""
    return (
        _IS_OPEN,
        _IC,
        _ISL,
        bool(rules.get("closure_key0", False)),
        bool(rules.get("silence_key0", False)),
        bool(rules.get("open_key2", False)),
    )


#: Decimals of the mouth form in a frame (as the weights of the sets).
FORM_DECIMALS = 4
#: A frame whose form is at least this far from 0 is heard spread (> 0) or rounded (< 0):
#: the classes of the other side are not given to it.
FORM_SIDE = 0.25
ROUNDED_CLASSES: frozenset[str] = frozenset({"strongly_rounded", "rounded", "tightly_rounded"})
SPREAD_CLASSES: frozenset[str] = frozenset({"strongly_spread", "spread", "tightly_spread"})
_ROUNDED = np.array([c in ROUNDED_CLASSES for c in CLASSES])
_SPREAD = np.array([c in SPREAD_CLASSES for c in CLASSES])
_CLOSED_ONLY = np.array([c in (CLOSED, SILENT) for c in CLASSES])
#: Added to a class score the geometry rules out (the rules choose among the others).
_RULED_OUT = -1.0e6


#: What ``kernels.viseme_labels`` reads of a model and the key rules, one record: whether
#: the model has a form head, its bias and gain, ``10 ** FORM_DECIMALS``; the classes
#: :func:`geometry_mask` rules out (0/1 per class of CLASSES) and what with; the open
#: classes, ``closed`` and ``silent`` and the switches of :data:`KEY_RULES` (0/1).
RULES = np.dtype(
    [
        ("has_form", np.uint8),
        ("form_bias", np.float64),
        ("form_gain", np.float64),
        ("form_scale", np.float64),
        ("form_side", np.float64),
        ("ruled_out", np.float64),
        ("rounded", np.uint8, (len(CLASSES),)),
        ("spread", np.uint8, (len(CLASSES),)),
        ("closed_only", np.uint8, (len(CLASSES),)),
        ("is_open", np.uint8, (len(CLASSES),)),
        ("closed", np.int64),
        ("silent", np.int64),
        ("closure_rule", np.uint8),
        ("silence_rule", np.uint8),
        ("open_rule", np.uint8),
    ]
)


def rules_record(rules: Mapping[str, bool], model: VisemeModel) -> npt.NDArray[np.void]:
    """The :data:`RULES` record of key rules ``rules`` and ``model``'s form head."""
    out = np.zeros(1, RULES)
    r = out[0]
    r["has_form"] = model.form_w2 is not None
    r["form_bias"], r["form_gain"] = model.form_b2, model.form_gain
    # (np.round's power of ten: 10.0 · 10.0 · …, exact for these decimals)
    r["form_scale"] = 10.0**FORM_DECIMALS
    r["form_side"], r["ruled_out"] = FORM_SIDE, _RULED_OUT
    r["rounded"], r["spread"], r["closed_only"] = _ROUNDED, _SPREAD, _CLOSED_ONLY
    is_open, closed, silent, closure_rule, silence_rule, open_rule = _rule_args(rules)
    r["is_open"], r["closed"], r["silent"] = is_open, closed, silent
    r["closure_rule"], r["silence_rule"], r["open_rule"] = closure_rule, silence_rule, open_rule
    return out


def geometry_mask(form: FloatArray, keys: npt.NDArray[np.int64]) -> FloatArray:
    """``(n, 9)`` score offsets that keep each frame's class consistent with its mouth:
    no rounded class where ``form >= FORM_SIDE``, no spread class where ``form <=
    -FORM_SIDE`` (a NaN form rules nothing out), no ``closed`` or ``silent`` where the key
    image shows the mouth open (1 or 2)."""
    f = np.asarray(form, dtype=np.float64)[:, None]
    k = np.asarray(keys)[:, None]
    out = np.where((f >= FORM_SIDE) & _ROUNDED, _RULED_OUT, 0.0)
    out = np.where((f <= -FORM_SIDE) & _SPREAD, _RULED_OUT, out)
    out = np.where((k != 0) & _CLOSED_ONLY, _RULED_OUT, out)
    return out


# ------------------------------------------------------------------------ streaming
class VisemeStage:
    """Per-frame viseme class, streaming, with the key images' look-ahead.

    ``observe(ef)`` for every ELT frame in order; ``label(ef, key, lip)`` (or
    :meth:`label_many`) once per decided frame in order.  State: the ELT frames observed
    whose cues are not yet due, the cue vectors of frames ``t - P .. t + R`` in one array
    (and of any frames observed beyond, until labelled), and the speaker state; ``P`` and
    ``R`` are the model's past and future context at this fps, so the state is bounded by
    the context plus however far ``observe`` runs ahead of ``label``.
    """

    def __init__(
        self,
        p: Params,
        lookahead: Lookahead,
        model: VisemeModel | None = None,
        rules: Mapping[str, bool] | None = None,
    ) -> None:
        self.model = model if model is not None else default_model()
        self.rules = dict(KEY_RULES if rules is None else rules)
        self._rules = rules_record(self.rules, self.model)
        self.offsets, self.reach = context(self.model.context_24, p.fps, lookahead)
        self._offsets = np.array(self.offsets, dtype=np.int64)
        # (as VisemeModel.logits reads them: (x - mean) / scale in float64)
        self._mean = np.ascontiguousarray(self.model.mean, dtype=np.float64)
        self._scale = np.ascontiguousarray(self.model.scale, dtype=np.float64)
        #: R (``reach``): how many frames past t a label may read (≤ the look-ahead).
        self.past = max(0, -min(self.offsets))
        self._pending: list[EltFrame] = []  # observed, cues not yet computed (in order)
        self._observed = 0  # frames observed: the next index observe() takes
        #: cue vectors of frames _first .. _first + len - 1
        self._cues: FloatArray = np.zeros((0, N_CUES))
        self._first = 0
        # The speaker state (SpeakerNorm's fields, kernels.N_* slots) and its mean band
        # vector, as kernels.viseme_cues updates them in place.
        nm = SpeakerNorm()
        self._speaker = np.array([nm.lf1, nm.lf2, nm.lf0, nm.n_formant, nm.n_pitch, nm.n_bands])
        self._speaker_bands = np.zeros(N_BANDS)
        self._norm = CueNorm.for_model(self.model, p.fps)

    @property
    def held(self) -> int:
        """Frames currently held (for tests of bounded state)."""
        return len(self._pending) + len(self._cues)

    def observe(self, ef: EltFrame) -> None:
        """Record one ELT frame (frames must come in index order, from 0; a frame already
        observed is ignored)."""
        if ef.index == self._observed:
            self._pending.append(ef)
            self._observed += 1
        elif ef.index > self._observed:
            raise ValueError(f"observe: frame {ef.index} before frame {self._observed}")

    def _advance(self, upto: int) -> None:
        """Compute cues (and advance the speaker means) through frame ``upto``:
        kernels.viseme_cues, i.e. SpeakerNorm.update + frame_cues per frame, compiled,
        then CueNorm's z-scores (kernels.cue_z), appended to the cues held, in one call."""
        k = 0
        while k < len(self._pending) and self._pending[k].index <= upto:
            k += 1
        if not k:
            return
        run, self._pending = self._pending[:k], self._pending[k:]
        if not len(self._cues):
            self._first = run[0].index
        zn = self._norm if self._norm is not None else _NO_NORM
        fields, bands = _cue_rows(run)
        self._cues = kernels.viseme_cues_z(
            self._cues,
            fields,
            bands,
            self._speaker,
            self._speaker_bands,
            _CUE_CONSTS,
            self._norm is not None,
            zn.mean,
            zn.var,
            zn.count,
            zn.floor,
            zn._consts,
        )

    @property
    def speaker(self) -> SpeakerNorm:
        """The speaker state after the frames whose cues are computed so far."""
        st = self._speaker
        seen = st[kernels.N_BANDS_SEEN]
        return SpeakerNorm(
            lf1=float(st[kernels.N_LF1]),
            lf2=float(st[kernels.N_LF2]),
            lf0=float(st[kernels.N_LF0]),
            n_formant=float(st[kernels.N_FORMANT]),
            n_pitch=float(st[kernels.N_PITCH]),
            bands=self._speaker_bands.copy() if seen > 0 else np.zeros(0),
            n_bands=float(seen),
        )

    def scores(self, ef: EltFrame, key: int, lip: float) -> FloatArray:
        """Class scores ``(9,)`` of decided frame ``ef`` (uses frames ≤ index + reach)."""
        out: FloatArray = self._scores_many([(ef, key, lip)])[0]
        return out

    def label(self, ef: EltFrame, key: int, lip: float) -> str:
        """The class name of decided frame ``ef`` (one of :data:`CLASSES`)."""
        return self.label_many([(ef, key, lip)])[0]

    def label_many(self, decided: Sequence[tuple[EltFrame, int, float]]) -> list[str]:
        """:meth:`label` for consecutive decided frames ``(ef, key, lip)``, in order, with
        one model evaluation for all of them (the same classes as one at a time: each
        frame still reads frames up to its own index + reach only)."""
        return self.label_form_many(decided)[0]

    def label_form_many(
        self, decided: Sequence[tuple[EltFrame, int, float]]
    ) -> tuple[list[str], FloatArray]:
        """:meth:`label_many` and each frame's mouth form ``(n,)`` (−1 rounded … +1
        spread, 4 decimals; NaN when the model has no form head).

        The class agrees with the geometry (:func:`geometry_mask`): a frame heard
        spread never gets a rounded class nor one heard rounded a spread class, and
        ``closed`` and ``silent`` only come with key 0."""
        if not decided:
            return [], np.zeros(0)
        out, meta, raw = self._output_layer(decided, raw_form=True)
        # the form's last steps, np.round, geometry_mask, the prior and the key rules
        best, form = kernels.viseme_labels(out, self.model.log_prior, meta, raw, self._rules)
        return [CLASSES[i] for i in best.tolist()], form

    def _scores_many(self, decided: Sequence[tuple[EltFrame, int, float]]) -> FloatArray:
        """Class scores ``(n, 9)`` of consecutive decided frames, one model evaluation."""
        if not decided:
            return np.zeros((0, len(CLASSES)))
        out, _, _ = self._output_layer(decided)
        scores: FloatArray = out + self.model.log_prior
        return scores

    def _output_layer(
        self, decided: Sequence[tuple[EltFrame, int, float]], raw_form: bool = False
    ) -> tuple[FloatArray, npt.NDArray[np.int64], FloatArray]:
        """:meth:`VisemeModel.logits` of consecutive decided frames (at least one) but
        for its last addition (``+ log_prior``), the same steps with fewer calls: the
        inputs standardised in one kernel (``kernels.viseme_z``), then
        :meth:`VisemeModel.combine`.  Also the frames' ``kernels.M_*`` columns, for the
        key rules, and their mouth form (:meth:`VisemeModel.combine_with_form`; with
        ``raw_form``, :meth:`VisemeModel.combine_with_raw_form`'s)."""
        for ef, _, _ in decided:
            self.observe(ef)
        last = decided[-1][0].index
        self._advance(last + self.reach)
        meta = np.array(
            [(ef.index, key, ef.closure, ef.silence) for ef, key, _ in decided], dtype=np.int64
        )
        lips = np.array([lip for _, _, lip in decided], dtype=np.float64)
        m = self.model
        z = kernels.viseme_z(
            self._cues, self._first, meta, lips, self._offsets, self.reach, self._mean, self._scale
        )
        out, form = m.combine_with_raw_form(z) if raw_form else m.combine_with_form(z)
        # keep the cues a later frame (> the last decided) can still read
        drop = min(len(self._cues), max(0, last + 1 - self.past - self._first))
        if drop:
            self._cues = self._cues[drop:]
            self._first += drop
        return out, meta, form
