"""The viseme model's training, end to end on a tiny set, and its leave-one-source-out folds."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from bench.train_visemes import Features, class_weights, cue_statistics, train, train_experts
from tests.harness import deadline, run

from bench import visemes as bv
from lipstream.core.analyze import analyze_samples
from lipstream.core.params import Params
from lipstream.core.visemes import CLASSES, N_CUES, VisemeModel, VisemeStage

REPO = Path(__file__).resolve().parents[2]


def test_tiny_training_run_end_to_end(
    tmp_path: Path, natural_speech: tuple[np.ndarray, int]
) -> None:
    """The one command that rebuilds the model, on a few utterances: a model the engine
    loads and runs, whose JSON records its data, code version and settings."""
    out = tmp_path / "model.json"
    env = {**os.environ, "PYTHONPATH": str(REPO / "service") + os.pathsep + str(REPO)}
    done = run(
        [sys.executable, "-m", "bench.train_visemes", "--tiny", "--out", str(out)],
        cwd=REPO,
        env=env,
        timeout=deadline(240),
        capture_output=True,
    )
    assert done.returncode == 0, done.stderr
    doc = json.loads(out.read_text())
    meta = doc["meta"]
    assert meta["trained_by"] == "python -m bench.train_visemes"
    assert len(meta["git_commit"]) >= 40 and len(meta["engine_digest"]) == 16
    assert meta["data"]["families"] == ["flite-cg", "praatio-mary"]
    assert meta["data"]["frames"] > 100 and meta["settings"]["hidden"] > 0
    model = VisemeModel.from_json(doc)
    # the engine runs with it: a stage built on this model labels real speech
    from lipstream.core import visemes as core_visemes

    x, sr = natural_speech
    old = core_visemes.default_model
    core_visemes.default_model = lambda: model  # type: ignore[assignment]
    try:
        frames = analyze_samples(x, sr).frames
    finally:
        core_visemes.default_model = old
    assert {f.extra["viseme"] for f in frames} <= set(CLASSES)


def _features(n: int, family: list[str], voice: list[str], rng: np.random.Generator) -> Features:
    """Frames whose cues give their class away; one utterance per voice."""
    y = rng.integers(0, len(CLASSES), n)
    raw = np.zeros((n, N_CUES))
    raw[:, : len(CLASSES)] = np.eye(len(CLASSES))[y] + 0.1 * rng.normal(size=(n, len(CLASSES)))
    z = np.zeros(n, dtype=np.int64)
    b = np.zeros(n, dtype=bool)
    return Features(
        raw,
        np.zeros(n),
        y,
        z,
        b,
        b,
        np.array(voice),
        np.array(family),
        np.array(voice),
        np.array(["en"] * n),
        # a form that the class gives away too (rounded classes −, spread +)
        np.where(y >= 5, -0.8, np.where((y >= 1) & (y <= 3), 0.8, 0.0)),
    )


def test_training_inputs_are_the_stage_inputs(natural_speech: tuple[np.ndarray, int]) -> None:
    """What the model is trained on is what VisemeStage gives it when serving: the cues
    of an utterance through CueNorm and the context stacking, frame for frame."""
    from bench.corpus import load_natural
    from bench.train_visemes import _Recorder, extract

    utt = next(u for u in load_natural() if u.family == "praatio-mary")
    f = extract([utt])
    mean, var = cue_statistics(f)
    rec = _Recorder()
    rec.cue_mean, rec.cue_var = mean, var

    def make(p: Params, la: int | None) -> VisemeStage:
        return VisemeStage(p, la, model=rec)  # type: ignore[arg-type]

    x, sr = utt.read()
    frames = bv.run_engine(x, sr, make_stage=make, chunk=1234)
    served = np.array(rec.inputs)
    assert len(frames) == len(served) == len(f.y)
    np.testing.assert_allclose(f.inputs(mean, var), served, rtol=0, atol=1e-12)
    # and the normalisation is not the identity: the stream's statistics move the cues
    assert not np.allclose(served[:, :N_CUES], f.raw[:, :N_CUES])


def test_loso_holds_out_the_family_and_its_shared_speakers(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Each fold trains without the held-out family and without any voice recorded by the
    same speaker (flite's kal is festival's kal diphone database). (Which frames each fold
    trains on is the point, not the model: its student and form head take 100 gradient
    steps instead of the MIN_DISTIL_STEPS of a real run.)"""
    import bench.train_visemes as tv

    monkeypatch.setattr(tv, "MIN_DISTIL_STEPS", 100)
    rng = np.random.default_rng(0)
    fam = ["festival-diphone"] * 40 + ["flite-diphone"] * 40 + ["espeak"] * 40
    voice = ["festival:kal_diphone"] * 40 + ["flite:kal"] * 40 + ["espeak:en+m2"] * 40
    feats = _features(120, fam, voice, rng)
    calls = []

    def fake_train(f: Features, **kw: object) -> VisemeModel:
        calls.append(len(f.y))
        return train(f, hidden=4, epochs=2)

    monkeypatch.setattr(tv, "train", fake_train)
    folds = bv.loso(feats, set())
    assert set(folds) == {"festival-diphone", "flite-diphone", "espeak"}
    # holding out either kal family leaves only espeak to train on; holding out espeak
    # leaves both kal families
    assert sorted(calls) == [40, 40, 80]
    for name in folds:
        assert sum(sum(r.values()) for r in folds[name].values()) == 40


def test_grouped_accuracy_and_class_weights() -> None:
    conf = {"spread": {"strongly_spread": 3, "neutral": 1}, "closed": {"silent": 2}}
    assert bv.grouped_accuracy(conf) == 5 / 6
    y = np.array([0] * 90 + [1] * 10)
    w = class_weights(y, 0.5)
    assert w[1] > w[0] and abs(float(np.mean(w[y])) - 1.0) < 1e-9


def test_training_makes_one_expert_per_family_and_one_for_natural(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Besides the all-data expert, each synthesiser family with enough frames and the
    natural recordings (every speaker group together) get an expert of their own; a
    family below MIN_EXPERT_FRAMES gets none.  The served scores are the mean of the
    log-probabilities of the experts that saw each class."""
    import bench.train_visemes as tv

    monkeypatch.setattr(tv, "MIN_EXPERT_FRAMES", 50)
    rng = np.random.default_rng(1)
    fam = ["espeak"] * 80 + ["flite-cg"] * 60 + ["mfa-michael"] * 30 + ["objteach-ja"] * 30
    fam += ["festival-clunits"] * 20
    feats = _features(len(fam), fam, [f"{f}:v" for f in fam], rng)
    model = train_experts(feats, hidden=4, epochs=300)
    assert model.experts == ("all", "espeak", "flite-cg", "natural")
    assert model.w1.shape[1] == 4 * 4 and model.w2.shape == (4, 4, len(CLASSES))
    # the product of experts, computed by hand from each expert's own layers
    x = feats.inputs(model.cue_mean, model.cue_var)[:7]  # type: ignore[arg-type]
    z = (x - model.mean) / model.scale
    logps = []
    for k in range(4):
        h = np.tanh(z @ model.w1[:, 4 * k : 4 * k + 4] + model.b1[4 * k : 4 * k + 4])
        lg = h @ model.w2[k] + model.b2[k]
        logps.append(lg - np.log(np.exp(lg).sum(axis=1, keepdims=True)))
    seen = np.asarray(model.seen)
    assert seen[0].all()  # the all-data expert saw every class
    by_hand = (np.array(logps) * seen[:, None, :]).sum(axis=0) / seen.sum(axis=0)
    np.testing.assert_allclose(model.logits(x), by_hand, atol=1e-9)
    # the frames give their class away: the product of experts finds it
    assert (model.logits(x).argmax(axis=1) == feats.y[:7]).mean() >= 0.5
    again = VisemeModel.from_json(json.loads(json.dumps(model.to_json())))
    assert again.experts == model.experts
    np.testing.assert_allclose(again.logits(x), model.logits(x), atol=1e-6)


def test_the_served_model_is_one_mlp_distilled_from_the_experts(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """train() serves one expert's worth of weights that labels the training frames as the
    product of experts does (nearly always)."""
    import bench.train_visemes as tv

    monkeypatch.setattr(tv, "MIN_EXPERT_FRAMES", 50)
    rng = np.random.default_rng(2)
    fam = ["espeak"] * 150 + ["flite-cg"] * 150 + ["mfa-michael"] * 100
    feats = _features(len(fam), fam, [f"{f}:v" for f in fam], rng)
    teacher = tv.train_experts(feats, hidden=6, epochs=300)
    student = tv.distil(teacher, feats, hidden=6, epochs=300, seed=0)
    assert len(teacher.experts) == 4 and student.experts == (
        "student of all + espeak + flite-cg + natural",
    )
    assert student.w1.shape == (teacher.mean.size, 6) and student.w2.shape == (1, 6, len(CLASSES))
    x = feats.inputs(teacher.cue_mean, teacher.cue_var)  # type: ignore[arg-type]
    agree = (student.logits(x).argmax(axis=1) == teacher.logits(x).argmax(axis=1)).mean()
    assert agree >= 0.9
