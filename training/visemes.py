"""Train the packaged viseme classifier (`service/lipstream/data/viseme_model.json`).

    python -m training.visemes [--augment 1] [--hidden 24] [--seed 0] [--out PATH]
    python -m training.visemes --tiny --out /tmp/m.json    # seconds: the end-to-end test

One command rebuilds the model from the repository and its packages on a fresh machine:
the training speech is `training.speech.load_training` (espeak-ng, festival and flite
voices with exact phone times, synthesised once into training/out/speech/; the natural
recordings of training/data/natural; `--augment N` seeded copies of each imitating other
speakers, rooms, noise and channels).  MBROLA voices are never used (they are kept for
independent evaluation).  Targets: the Fig. 17 class of the phone at each frame's time
(training/data/phones.json, per language).

Inputs go through the engine's own Session and its `VisemeStage` (`training.engine`, with
a recording stand-in for the model), so training and serving see identical features.  They
are cached per utterance in training/out/viseme_features/, keyed by a hash of the audio,
the phone times, the frame rate and look-ahead, and the source of the engine (every
`lipstream/core/*.py`, and `training/engine.py`): a change to the engine re-extracts,
nothing is keyed by hand.

The model: first a product of experts on standardised inputs, each one tanh hidden layer →
9 softmax outputs (scikit-learn's MLPClassifier, Adam, L2), with class weights ∝
frequency^-BALANCE so rare classes (f/v, ʃ/ʒ) keep a usable recall; one expert on all the
training speech, one on each synthesiser family and one on the natural recordings; their
log-probabilities are averaged.  Then one MLP of the same size is distilled from it (an
MLPRegressor on the product's centred scores over the training frames): it keeps most of
what the product gains on held-out voices at the cost of one expert.  int8-quantised in
the JSON.  Its hyper-parameters
are fixed here, not selected on any test group.  The JSON's `meta` records the data
(families, voices, utterances, frames), the code version (git commit and the engine
digest) and the settings.

`bench.visemes` runs the leave-one-source-out validation with this same training function,
and scores with :func:`summarise` and :func:`truth_labels` as the report here does.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from lipstream.core.params import DEFAULT_FPS, OFFLINE, Lookahead, make_params
from lipstream.core.visemes import (
    CLASSES,
    CONTEXT_24,
    CUE_NAMES,
    CUE_NORM_MEMORY_24,
    CUE_NORM_PRIOR_24,
    FORM_DECIMALS,
    KEY_RULES,
    N_CUES,
    CueNorm,
    VisemeModel,
    apply_key_rules_many,
    context,
    geometry_mask,
    model_input,
)
from training.corpus import REPO_ROOT, Utterance, phone_index
from training.engine import Decided, run_engine
from training.form import GRID_S as FORM_GRID_S
from training.form import truth_curve as form_curve

FloatArray = npt.NDArray[np.float64]
MODEL_PATH = REPO_ROOT / "service" / "lipstream" / "data" / "viseme_model.json"
FEATURE_CACHE = REPO_ROOT / "training" / "out" / "viseme_features"
CORE_DIR = REPO_ROOT / "service" / "lipstream" / "core"
ENGINE = Path(__file__).with_name("engine.py")
LABIAL_MODEL = REPO_ROOT / "service" / "lipstream" / "data" / "labial_model.json"

HIDDEN = 24
BALANCE = 0.5  # class weight ∝ frequency^-BALANCE (0 = none, 1 = fully balanced)
L2 = 1e-4
LEARNING_RATE = 3e-3
BATCH = 256
EPOCHS = 20
#: A group of the training speech (training.visemes.expert_groups) gets an expert of its
#: own from this many frames with truth (festival's cluster-unit Russian voice, about
#: 1 300, has none; festival's HTS voices, about 3 100, the smallest that has one).
MIN_EXPERT_FRAMES = 2000
#: The distilled network's fewest gradient steps: what the whole training speech gives it
#: in EPOCHS epochs (about 4 000).
MIN_DISTIL_STEPS = 4000
#: The form head's output is scaled by this (a regression shrinks towards the mean on
#: voices it never heard; chosen on the synthetic folds of bench.visemes only).
FORM_GAIN = 1.5
#: The form head's L2 penalty (scikit-learn's alpha), 3 000 times the classifiers': a
#: head that fits the training voices less closely hears unheard ones better (chosen on
#: the synthetic folds of bench.visemes only, from 1e-4, 0.3, 1 and 10; bench/RESULTS.md
#: "Mouth form heard (D12), voices held out").
FORM_L2 = 0.3
#: Augmented copies per utterance: none, since one copy did not raise the held-out accuracy
#: on the synthetic folds (bench/RESULTS.md at 67500f5, "Visemes"; not re-measured).
AUGMENT = 0
#: Every STRIDE-th frame is trained on: neighbouring frames (41.7 ms apart, 5-frame
#: context) are near copies, and half the frames train as well in half the time.
STRIDE = 2
#: Cues the model is not given (their inputs are standardised to 0 at every offset):
#: set by LIPSTREAM_VISEME_DROP (comma-separated cue names) for ablations.
DROP_CUES: tuple[str, ...] = tuple(
    c for c in os.environ.get("LIPSTREAM_VISEME_DROP", "").split(",") if c
)


# ------------------------------------------------------------------------ truth and scores
SPEECH_CLASSES: tuple[str, ...] = tuple(c for c in CLASSES if c != "silent")
#: Frames of each true class (rows) by the class given (columns).
Confusion = dict[str, dict[str, int]]
#: Three-letter names of the classes, for the tables.
ABBR = {
    "closed": "clo",
    "strongly_spread": "sSp",
    "spread": "spr",
    "tightly_spread": "tSp",
    "neutral": "neu",
    "strongly_rounded": "sRo",
    "rounded": "rou",
    "tightly_rounded": "tRo",
    "silent": "sil",
}


def truth_labels(utt: Utterance, n: int, fps: int) -> list[str | None]:
    """Viseme of the phone at each frame time i/fps (silent outside phones, None = noise)."""
    t = np.arange(n) / fps
    idx = phone_index(utt.phones, t)
    out: list[str | None] = []
    for i in idx:
        out.append("silent" if i < 0 else utt.phones[int(i)].cls.viseme)
    return out


def summarise(conf: Confusion) -> dict[str, Any]:
    """Speech-frame accuracy, all-frame accuracy, per-class recall, frame counts."""
    speech_n = sum(sum(conf.get(c, {}).values()) for c in SPEECH_CLASSES)
    speech_ok = sum(conf.get(c, {}).get(c, 0) for c in SPEECH_CLASSES)
    all_n = sum(sum(r.values()) for r in conf.values())
    all_ok = sum(r.get(c, 0) for c, r in conf.items())
    recall: dict[str, float | None] = {}
    support: dict[str, int] = {}
    for c in CLASSES:
        n = sum(conf.get(c, {}).values())
        support[c] = n
        recall[c] = conf.get(c, {}).get(c, 0) / n if n else None
    speech_recalls = [r for c, r in recall.items() if c in SPEECH_CLASSES and r is not None]
    return {
        "speech_accuracy": speech_ok / speech_n if speech_n else None,
        "all_accuracy": all_ok / all_n if all_n else None,
        "min_recall": min(speech_recalls) if speech_recalls else None,
        "balanced_accuracy": float(np.mean(speech_recalls)) if speech_recalls else None,
        "speech_frames": speech_n,
        "frames": all_n,
        "recall": recall,
        "support": support,
    }


# ------------------------------------------------------------------------ features
class _Recorder:
    """Stands in for the model inside VisemeStage: keeps each input, scores all zero.

    With no cue statistics (``cue_mean`` None) the stage gives it raw cues, and with a
    standardisation of mean 0 and scale 1 its inputs unchanged."""

    def __init__(self) -> None:
        self.context_24 = CONTEXT_24
        self.cue_mean: FloatArray | None = None
        self.cue_var: FloatArray | None = None
        d = len(CONTEXT_24) * N_CUES + 4
        self.mean, self.scale = np.zeros(d), np.ones(d)
        self.log_prior = np.zeros(len(CLASSES))
        # no form head (the stage's compiled last steps read these)
        self.form_w2: FloatArray | None = None
        self.form_b2, self.form_gain = 0.0, 1.0
        self.inputs: list[FloatArray] = []

    def logits(self, x: FloatArray) -> FloatArray:
        return self.combine(x)

    def combine(self, z: FloatArray) -> FloatArray:
        return self.combine_with_form(z)[0]

    def combine_with_form(self, z: FloatArray) -> tuple[FloatArray, FloatArray]:
        self.inputs.extend(row.copy() for row in z)  # one row per frame, however batched
        return np.zeros((len(z), len(CLASSES))), np.full(len(z), np.nan)

    def combine_with_raw_form(self, z: FloatArray) -> tuple[FloatArray, FloatArray]:
        return self.combine_with_form(z)


@cache
def engine_digest() -> str:
    """Hash of the engine's source (every lipstream/core/*.py) and of the lip-closure model
    its key images use: the feature cache's key."""
    h = hashlib.sha256()
    for p in [*sorted(CORE_DIR.glob("*.py")), ENGINE]:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    h.update(LABIAL_MODEL.read_bytes())  # the key images the features carry depend on it
    return h.hexdigest()[:16]


def _cache_key(u: Utterance, fps: int, lookahead_ms: float | None) -> str:
    h = hashlib.sha256()
    h.update(u.wav.read_bytes())
    phones = [[round(p.start, 6), round(p.end, 6), p.cls.viseme] for p in u.phones]
    h.update(json.dumps([phones, fps, lookahead_ms, engine_digest()]).encode())
    return h.hexdigest()[:24]


@dataclass
class Features:
    """Per-frame arrays over many utterances (n frames; each utterance's frames
    contiguous and in order, every frame the engine gave, y = -1 past its phones)."""

    raw: FloatArray  # (n, N_CUES) the frame's cues before CueNorm
    lip: FloatArray  # (n,) lip height the stage was given
    y: npt.NDArray[np.int64]  # (n,) class index, -1 = no truth (noise, past the phones)
    key: npt.NDArray[np.int64]
    closure: npt.NDArray[np.bool_]
    silence: npt.NDArray[np.bool_]
    utt: npt.NDArray[np.str_]
    family: npt.NDArray[np.str_]
    voice: npt.NDArray[np.str_]
    lang: npt.NDArray[np.str_]
    #: (n,) the mouth-form truth at the frame (training.form; silence 0, NaN: no truth)
    form: FloatArray
    fps: int = DEFAULT_FPS
    lookahead: Lookahead = OFFLINE  # the stage's look-ahead (frames; OFFLINE: no limit)

    def take(self, mask: npt.NDArray[np.bool_]) -> Features:
        """The frames of ``mask``, which must select whole utterances."""
        cols = {n: getattr(self, n) for n in self.__dataclass_fields__}
        per_frame = {n: v[mask] for n, v in cols.items() if isinstance(v, np.ndarray)}
        return Features(**per_frame, fps=self.fps, lookahead=self.lookahead)

    def inputs(self, cue_mean: FloatArray, cue_var: FloatArray) -> FloatArray:
        """The model inputs ``(n, d)`` VisemeStage builds for these frames with a model of
        these cue statistics: CueNorm and model_input over each utterance in order."""
        offsets, reach = context(CONTEXT_24, self.fps, self.lookahead)
        out = []
        starts = np.flatnonzero(np.r_[True, self.utt[1:] != self.utt[:-1]])
        for a, b in zip(starts, [*starts[1:], len(self.utt)], strict=True):
            z = CueNorm.at_fps(cue_mean, cue_var, self.fps).push(self.raw[a:b], ~self.silence[a:b])
            ts = np.arange(b - a, dtype=np.int64)
            out.append(model_input(z, 0, ts, offsets, reach, self.key[a:b], self.lip[a:b]))
        return np.concatenate(out) if out else np.zeros((0, len(offsets) * N_CUES + 4))


def extract(
    utts: Sequence[Utterance], fps: int = DEFAULT_FPS, lookahead_ms: float | None = None
) -> Features:
    """Cues, keys and truth for every frame of `utts` (cached per utterance)."""
    FEATURE_CACHE.mkdir(parents=True, exist_ok=True)
    offsets, _ = context(CONTEXT_24, fps, OFFLINE)
    i0 = offsets.index(0)
    parts: list[tuple[Any, ...]] = []
    # the look-ahead the Session gives its viseme stage (streaming: the filter's)
    lookahead = make_params(fps=fps, lookahead_ms=lookahead_ms).lookahead
    for u in utts:
        cache_file = FEATURE_CACHE / f"{_cache_key(u, fps, lookahead_ms)}.npz"
        if cache_file.exists():
            z = np.load(cache_file)
            raw, lip, y, k, c, s = (z[n] for n in ("raw", "lip", "y", "key", "closure", "silence"))
        else:
            rec = _Recorder()
            samples, sr = u.read()
            frames: list[Decided] = run_engine(
                samples,
                sr,
                fps=fps,
                lookahead_ms=lookahead_ms,
                viseme_model=rec,  # type: ignore[arg-type]
            )
            n = len(frames)
            rows = np.array(rec.inputs)
            raw = rows[:, i0 * N_CUES : (i0 + 1) * N_CUES]
            lip = rows[:, -1]
            n_truth = sum(1 for f in frames if f.ef.index / fps < u.duration)
            truth = truth_labels(u, n_truth, fps) + [None] * (n - n_truth)
            y = np.array([-1 if t is None else CLASSES.index(t) for t in truth], dtype=np.int64)
            k = np.array([f.key for f in frames], dtype=np.int64)
            c = np.array([f.ef.closure for f in frames], dtype=bool)
            s = np.array([f.ef.silence for f in frames], dtype=bool)
            np.savez(cache_file, raw=raw, lip=lip, y=y, key=k, closure=c, silence=s)
        n = len(y)
        tags = tuple(np.full(n, v) for v in (u.id, u.family or u.source, u.voice, u.language))
        parts.append((raw, lip, y, k, c, s, *tags, form_truth(u, n, fps)))
    if not parts:
        raise ValueError("extract: no utterances")
    raw, lip, y, k, c, s, utt, family, voice, lang, form = (
        np.concatenate(col) for col in zip(*parts, strict=True)
    )
    return Features(
        raw, lip, y, k, c, s, utt, family, voice, lang, form, fps=fps, lookahead=lookahead
    )


def form_truth(u: Utterance, n: int, fps: int) -> FloatArray:
    """The form truth the model is trained on at frames ``0 .. n-1``: training.form's curve
    (silence 0), NaN in noise and past the alignment."""
    grid, curve = form_curve(u.phones)
    i = np.rint(np.arange(n) / fps / FORM_GRID_S).astype(np.int64)
    out = np.full(n, np.nan)
    ok = i < len(grid)
    out[ok] = curve[i[ok]]
    return out


# ------------------------------------------------------------------------ training
def class_weights(y: npt.NDArray[np.int64], balance: float) -> FloatArray:
    """Per-class weights ∝ frequency^-balance, normalised to a mean sample weight of 1."""
    n = len(y)
    counts = np.bincount(y, minlength=len(CLASSES)).astype(np.float64)
    cw = np.where(counts > 0, (counts / n + 1e-9) ** -balance, 0.0)
    cw /= (cw * counts).sum() / n
    return cw


def cue_statistics(f: Features) -> tuple[FloatArray, FloatArray]:
    """Mean and variance of each raw cue over the speech frames (not flagged silence) of
    `f`: where CueNorm starts a stream."""
    speech = f.raw[~f.silence] if (~f.silence).any() else f.raw
    return speech.mean(axis=0), speech.var(axis=0)


def expert_groups(f: Features) -> npt.NDArray[np.str_]:
    """Which expert each frame trains besides the all-data one: its synthesiser family,
    or ``natural`` for every natural recording."""
    from training.speech import SYNTHETIC_FAMILIES

    return np.where(np.isin(f.family, SYNTHETIC_FAMILIES), f.family, "natural")


def _mlp_settings(hidden: int, epochs: int, seed: int) -> dict[str, Any]:
    """scikit-learn's MLP settings of every network here (experts and student)."""
    return {
        "hidden_layer_sizes": (hidden,),
        "activation": "tanh",
        "solver": "adam",
        "alpha": L2,
        "batch_size": BATCH,
        "learning_rate_init": LEARNING_RATE,
        "max_iter": epochs,
        "shuffle": True,
        "random_state": seed,
        "n_iter_no_change": epochs,  # a fixed number of epochs: no early stop on noise
    }


def _fit_mlp(
    z: npt.NDArray[np.float32],
    y: npt.NDArray[np.int64],
    *,
    hidden: int,
    epochs: int,
    seed: int,
    balance: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """One expert on standardised inputs: (w1 (d, h), b1 (h,), w2 (h, 9), b2 (9,)), with
    a class sklearn did not see scored -30 (and marked unseen by the caller)."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.neural_network import MLPClassifier
    from sklearn.utils._testing import ignore_warnings

    clf = MLPClassifier(**_mlp_settings(hidden, epochs, seed))
    with ignore_warnings(category=ConvergenceWarning):
        clf.fit(z, y, sample_weight=class_weights(y, balance)[y])
    # sklearn's classes_ are the labels present; the model scores all 9 (absent: -inf-like)
    w2 = np.zeros((hidden, len(CLASSES)))
    b2 = np.full(len(CLASSES), -30.0)
    present = clf.classes_.astype(np.int64)
    if len(present) == 2:  # sklearn keeps one logistic output for two classes
        w2[:, present[1]] = clf.coefs_[1][:, 0]
        b2[present[1]] = clf.intercepts_[1][0]
        b2[present[0]] = 0.0
    else:
        w2[:, present] = clf.coefs_[1]
        b2[present] = clf.intercepts_[1]
    return clf.coefs_[0], clf.intercepts_[0], w2, b2


def train(
    f: Features,
    *,
    hidden: int = HIDDEN,
    epochs: int = EPOCHS,
    seed: int = 0,
    balance: float = BALANCE,
) -> VisemeModel:
    """The served model for the frames of `f`: one MLP of `hidden` units distilled from the
    product of experts of :func:`train_experts` (it learns the experts' combined scores on
    the training frames), so it costs one expert's evaluation."""
    teacher = train_experts(f, hidden=hidden, epochs=epochs, seed=seed, balance=balance)
    student = distil(teacher, f, hidden=hidden, epochs=epochs, seed=seed)
    return with_form(student, f, hidden=hidden, epochs=epochs, seed=seed)


def with_form(
    model: VisemeModel, f: Features, *, hidden: int, epochs: int, seed: int
) -> VisemeModel:
    """``model`` with a mouth-form head (D12): one tanh layer of ``hidden`` units on the
    model's standardised inputs, regressed on the form truth of the training frames of `f`
    (scikit-learn's MLPRegressor, the experts' settings, at least MIN_DISTIL_STEPS steps),
    its output times FORM_GAIN, with the L2 penalty FORM_L2; as loaded from its JSON."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.neural_network import MLPRegressor
    from sklearn.utils._testing import ignore_warnings

    assert model.cue_mean is not None and model.cue_var is not None
    ok = np.flatnonzero((f.y >= 0) & np.isfinite(f.form))[::STRIDE]
    z = (f.inputs(model.cue_mean, model.cue_var)[ok] - model.mean) / model.scale
    batches = -(-len(ok) // BATCH)
    settings = _mlp_settings(hidden, max(epochs, -(-MIN_DISTIL_STEPS // batches)), seed)
    settings["alpha"] = FORM_L2
    reg = MLPRegressor(**settings)
    with ignore_warnings(category=ConvergenceWarning):
        reg.fit(z.astype(np.float32), f.form[ok])
    out = dataclasses.replace(
        model,
        form_w1=reg.coefs_[0].astype(np.float64),
        form_b1=reg.intercepts_[0].astype(np.float64),
        form_w2=reg.coefs_[1][:, 0].astype(np.float64),
        form_b2=float(reg.intercepts_[1][0]),
        form_gain=FORM_GAIN,
    )
    return VisemeModel.from_json(out.to_json())  # int8 weights, as served


def distil(
    teacher: VisemeModel, f: Features, *, hidden: int, epochs: int, seed: int
) -> VisemeModel:
    """One MLP (tanh hidden layer, linear outputs) regressed on the teacher's scores
    (:meth:`VisemeModel.combine`, centred per frame) over the training frames of `f`, on the
    teacher's standardised inputs; as loaded from its JSON."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.neural_network import MLPRegressor
    from sklearn.utils._testing import ignore_warnings

    assert teacher.cue_mean is not None and teacher.cue_var is not None
    ok = np.flatnonzero(f.y >= 0)[::STRIDE]
    z = (f.inputs(teacher.cue_mean, teacher.cue_var)[ok] - teacher.mean) / teacher.scale
    target = teacher.combine(z)
    target -= target.mean(axis=1, keepdims=True)
    # at least MIN_DISTIL_STEPS gradient steps (a small training set, one family's, would
    # otherwise leave the student far from its teacher)
    batches = -(-len(ok) // BATCH)
    reg = MLPRegressor(**_mlp_settings(hidden, max(epochs, -(-MIN_DISTIL_STEPS // batches)), seed))
    with ignore_warnings(category=ConvergenceWarning):
        reg.fit(z.astype(np.float32), target)
    seen = np.asarray(np.asarray(teacher.seen).any(axis=0), dtype=bool)  # (9,)
    b2 = np.where(seen, reg.intercepts_[1], -30.0)  # a class never seen stays unlikely
    student = VisemeModel(
        teacher.mean,
        teacher.scale,
        reg.coefs_[0],
        reg.intercepts_[0],
        reg.coefs_[1][None],
        b2[None],
        np.zeros(len(CLASSES)),
        context_24=teacher.context_24,
        cue_mean=teacher.cue_mean,
        cue_var=teacher.cue_var,
        experts=("student of " + " + ".join(teacher.experts),),
        seen=seen[None],
    )
    return VisemeModel.from_json(student.to_json())  # int8 weights, as served


def train_experts(
    f: Features,
    *,
    hidden: int = HIDDEN,
    epochs: int = EPOCHS,
    seed: int = 0,
    balance: float = BALANCE,
) -> VisemeModel:
    """Fit the experts on the frames of `f` with truth (y ≥ 0), on the inputs VisemeStage
    builds with the cue statistics of `f`: one MLP on all of them, one per
    :func:`expert_groups` group with at least MIN_EXPERT_FRAMES; their product as loaded
    from its JSON."""
    cue_mean, cue_var = cue_statistics(f)
    ok = np.flatnonzero(f.y >= 0)
    x_all = f.inputs(cue_mean, cue_var)
    x = x_all[ok[::STRIDE]]
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale = np.where(scale > 1e-6, scale, 1.0)
    for name in DROP_CUES:
        cols = [k * N_CUES + CUE_NAMES.index(name) for k in range(len(CONTEXT_24))]
        mean[cols], scale[cols] = 0.0, 1e12  # standardised to 0: the cue is not seen
    z_all = ((x_all - mean) / scale).astype(np.float32)  # float32: twice as fast, same model
    group = expert_groups(f)
    parts: list[tuple[str, npt.NDArray[np.intp]]] = [("all", ok)]
    for g in sorted(set(group[ok].tolist())):
        rows = ok[group[ok] == g]
        if len(rows) >= MIN_EXPERT_FRAMES:
            parts.append((g, rows))
    fitted = [
        _fit_mlp(
            z_all[rows[::STRIDE]],
            f.y[rows[::STRIDE]],
            hidden=hidden,
            epochs=epochs,
            seed=seed,
            balance=balance,
        )
        for _, rows in parts
    ]
    model = VisemeModel(
        mean,
        scale,
        np.concatenate([w1 for w1, _, _, _ in fitted], axis=1),
        np.concatenate([b1 for _, b1, _, _ in fitted]),
        np.stack([w2 for _, _, w2, _ in fitted]),
        np.stack([b2 for _, _, _, b2 in fitted]),
        np.zeros(9),
        cue_mean=cue_mean,
        cue_var=cue_var,
        experts=tuple(name for name, _ in parts),
        seen=np.array([np.isin(np.arange(len(CLASSES)), f.y[rows[::STRIDE]]) for _, rows in parts]),
    )
    return VisemeModel.from_json(model.to_json())  # int8 weights, as served


def predict(model: VisemeModel, f: Features, key_rules: bool = True) -> list[str]:
    """Labels as VisemeStage gives them (same scores, same key and geometry rules)."""
    return predict_with_form(model, f, key_rules)[0]


def predict_with_form(
    model: VisemeModel, f: Features, key_rules: bool = True
) -> tuple[list[str], FloatArray]:
    """Labels and mouth forms as VisemeStage gives them."""
    assert model.cue_mean is not None and model.cue_var is not None
    x = f.inputs(model.cue_mean, model.cue_var)
    scores, form = model.combine_with_form((x - model.mean) / model.scale)
    form = np.round(form, FORM_DECIMALS)
    scores = scores + model.log_prior + geometry_mask(form, f.key)
    rules = KEY_RULES if key_rules else {}
    return apply_key_rules_many(scores, f.closure, f.silence, f.key, rules), form


def confusion(
    f: Features, pred: Sequence[str], mask: npt.NDArray[np.bool_] | None = None
) -> dict[str, dict[str, int]]:
    conf: dict[str, dict[str, int]] = {}
    for i, (t, p) in enumerate(zip(f.y, pred, strict=True)):
        if t < 0 or (mask is not None and not mask[i]):
            continue
        row = conf.setdefault(CLASSES[int(t)], {})
        row[p] = row.get(p, 0) + 1
    return conf


def report(name: str, conf: dict[str, dict[str, int]]) -> str:
    s = summarise(conf)
    rec = " ".join(f"{ABBR[c]}={100 * (s['recall'][c] or 0):.0f}" for c in SPEECH_CLASSES)

    def pct(k: str) -> float:
        return 100.0 * float(s[k] or 0.0)

    return (
        f"{name:28s} speech {pct('speech_accuracy'):5.1f}  all {pct('all_accuracy'):5.1f}"
        f"  bal {pct('balanced_accuracy'):5.1f}  min {pct('min_recall'):4.0f}  {rec}"
    )


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
        dirty = subprocess.run(
            ["git", "-C", str(REPO_ROOT), "status", "--porcelain", "--", "service", "training"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
        return out.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def training_utterances(augment: int, tiny: bool) -> list[Utterance]:
    from training.speech import load_training

    if tiny:  # a few utterances of two families: the end-to-end test
        utts = load_training(families=["flite-cg", "praatio-mary"], languages=["en"])
        return utts[:3] + [u for u in utts if u.family == "praatio-mary"]
    return load_training(augment=augment)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--hidden", type=int, default=HIDDEN)
    ap.add_argument("--epochs", type=int, default=EPOCHS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--balance", type=float, default=BALANCE)
    ap.add_argument("--augment", type=int, default=AUGMENT, help="augmented copies per utterance")
    ap.add_argument("--tiny", action="store_true", help="a few utterances, a few epochs (tests)")
    ap.add_argument("--out", type=Path, default=MODEL_PATH)
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    utts = training_utterances(args.augment, args.tiny)
    trn = extract(utts)
    epochs = 3 if args.tiny else args.epochs
    print(f"[{len(utts)} utterances, {len(trn.y)} frames in {time.perf_counter() - t0:.0f} s]")
    model = train(trn, hidden=args.hidden, epochs=epochs, seed=args.seed, balance=args.balance)
    print(report("train (seen)", confusion(trn, predict(model, trn))))
    voices = sorted({(u.family or u.source, u.voice) for u in utts})
    meta = {
        "trained_by": "python -m training.visemes",
        "git_commit": git_commit(),
        "engine_digest": engine_digest(),
        "settings": {
            "hidden": args.hidden,
            "epochs": epochs,
            "seed": args.seed,
            "balance": args.balance,
            "l2": L2,
            "learning_rate": LEARNING_RATE,
            "batch": BATCH,
            "stride": STRIDE,
            "min_expert_frames": MIN_EXPERT_FRAMES,
            "min_distil_steps": MIN_DISTIL_STEPS,
            "form_gain": FORM_GAIN,
            "form_l2": FORM_L2,
            "served": list(model.experts),
            "dropped_cues": list(DROP_CUES),
            "augment": 0 if args.tiny else args.augment,
            "fps": DEFAULT_FPS,
            "context_24": list(CONTEXT_24),
            "cue_norm": {"prior_24": CUE_NORM_PRIOR_24, "memory_24": CUE_NORM_MEMORY_24},
        },
        "data": {
            "families": sorted({f for f, _ in voices}),
            "voices": [f"{f}/{v}" for f, v in voices],
            "languages": sorted({u.language for u in utts}),
            "utterances": len(utts),
            "frames": int((trn.y >= 0).sum()),
            "sources": "training/speech.py (synthetic), training/data/natural (SOURCES.md)",
        },
        "seconds": round(time.perf_counter() - t0, 1),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(model.to_json(meta), separators=(",", ":")) + "\n", encoding="utf-8"
    )
    print(f"written {args.out} ({args.out.stat().st_size} bytes) in {meta['seconds']} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
