"""The leave-one-source-out folds of the viseme benchmark, and its 4-way score."""

from __future__ import annotations

import numpy as np
import pytest

from bench import visemes as bv
from lipstream.core.visemes import VisemeModel
from tests.training.test_train_visemes import _features
from training.visemes import Features, train


def test_loso_holds_out_the_family_and_its_shared_speakers(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Each fold trains without the held-out family and without any voice recorded by the
    same speaker (flite's kal is festival's kal diphone database). (Which frames each fold
    trains on is the point, not the model: its student and form head take 100 gradient
    steps instead of the MIN_DISTIL_STEPS of a real run.)"""
    import training.visemes as tv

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


def test_grouped_accuracy() -> None:
    conf = {"spread": {"strongly_spread": 3, "neutral": 1}, "closed": {"silent": 2}}
    assert bv.grouped_accuracy(conf) == 5 / 6
