"""D11, lip closures heard in the audio (``core/labial.py`` and the level rule's use of it)."""

from __future__ import annotations

import numpy as np
import pytest

from lipstream.core import formants, kernels, labial, lipheight
from lipstream.core.analyze import analyze_samples
from lipstream.core.labial import LabialModel, LabialStage
from lipstream.core.params import make_params
from lipstream.core.pcm import Framer
from lipstream.core.session import output_frames
from lipstream.core.streaming import LimitedFilter


def _elt(x: np.ndarray, sr: int) -> list[lipheight.EltFrame]:
    p = make_params(sample_rate=sr)
    framer, tracker, elt = Framer(sr), lipheight.LipHeightTracker(p), lipheight.EltStage(p)
    out = []
    for final, w in ((False, framer.push(x)), (True, framer.flush())):
        feats = formants.analyse(w, sr, p.lpc_cutoff_hz, p.lpc_order)
        n_out = output_frames(framer.total, sr, p.fps) if final else None
        out += elt.push(tracker.push(feats), feats, final_total=n_out)
    return out


def _probabilities(
    frames: list[lipheight.EltFrame], sizes: list[int], la: int | None
) -> np.ndarray:
    stage = LabialStage(labial.default_model(), la, 24)
    got, i = [], 0
    for n in sizes:
        part = frames[i : i + n]
        i += n
        stage.push(lipheight.elt_fields(part), np.array([f.bands for f in part], np.float64))
        got.append(stage.probabilities(len(frames), final=False))
    got.append(stage.probabilities(len(frames), final=True))
    return np.concatenate(got)


@pytest.mark.parametrize("la", [0, 1, 3, None])
def test_probabilities_do_not_depend_on_the_chunking(
    natural_speech: tuple[np.ndarray, int], la: int | None
) -> None:
    x, sr = natural_speech
    frames = _elt(x, sr)
    whole = _probabilities(frames, [len(frames)], la)
    assert whole.shape == (len(frames),) and np.isfinite(whole).all()
    assert 0.02 < float(np.mean(whole >= labial.default_model().on)) < 0.5
    rng = np.random.default_rng(3)
    sizes = list(rng.integers(1, 9, size=len(frames)))
    assert _probabilities(frames, sizes, la).tobytes() == whole.tobytes()
    ones = _probabilities(frames, [1] * len(frames), la)
    assert ones.tobytes() == whole.tobytes()


def test_the_stage_holds_a_bounded_history(natural_speech: tuple[np.ndarray, int]) -> None:
    x, sr = natural_speech
    frames = _elt(x, sr)
    stage = LabialStage(labial.default_model(), 1, 24)
    most = 0
    for f in frames:
        stage.push(lipheight.elt_fields([f]), np.asarray(f.bands, np.float64)[None, :])
        stage.probabilities(len(frames), final=False)
        most = max(most, stage.held)
    assert most <= labial.HISTORY + 2


def _constant(p: float) -> LabialModel:
    """A model that finds every frame this likely closed (no cue has a say)."""
    m = labial.default_model()
    logit = float(np.log(p / (1 - p)))
    zero = np.zeros(labial.N_FEATURES)
    return LabialModel(m.mean, m.scale, zero, logit, m.on, m.reopen, m.low_min, m.row_mean)


def _keys(x: np.ndarray, sr: int, model: LabialModel | None, **tuning: object) -> list[int]:
    p = make_params(sample_rate=sr, **tuning)  # type: ignore[arg-type]
    filt = LimitedFilter(p, p.lookahead_frames, labial=model)
    frames = _elt(x, sr)
    out = filt.push_many(frames) + filt.flush()
    return [k for _, k, _ in out]


def test_unlikely_closures_stay_open_and_a_likely_run_closes_once(
    natural_speech: tuple[np.ndarray, int],
) -> None:
    """With every frame unlikely (p = 0.01), no D4 closure closes the mouth: only pauses
    do; with every frame likely (p = 0.99), one run, so at most its first frame is added."""
    x, sr = natural_speech
    off = _keys(x, sr, None, labial_closure=False)
    never = _keys(x, sr, _constant(0.01))
    always = _keys(x, sr, _constant(0.99))
    closed = lambda ks: {i for i, k in enumerate(ks) if k == 0}  # noqa: E731
    assert closed(never) < closed(off)  # D4 closures reopened, nothing else closes
    assert len(closed(always) - closed(off)) <= 1


def test_the_rule_needs_a_strong_low_band(natural_speech: tuple[np.ndarray, int]) -> None:
    """A likely run whose first frame has little energy below 400 Hz does not close."""
    x, sr = natural_speech
    m = _constant(0.99)
    strict = LabialModel(m.mean, m.scale, m.weights, m.bias, m.on, m.reopen, 1.0, m.row_mean)
    off = _keys(x, sr, None, labial_closure=False)
    got = _keys(x, sr, strict)
    closed = lambda ks: {i for i, k in enumerate(ks) if k == 0}  # noqa: E731
    assert closed(got) <= closed(off)


def test_the_switch_turns_it_off(natural_speech: tuple[np.ndarray, int]) -> None:
    x, sr = natural_speech
    on = [f.key for f in analyze_samples(x, sr).frames]
    off = [f.key for f in analyze_samples(x, sr, labial_closure=False).frames]
    assert on != off
    assert len(on) == len(off)


def test_a_bad_model_is_refused() -> None:
    m = labial.default_model()
    with pytest.raises(ValueError, match="weights"):
        LabialModel(m.mean, m.scale, m.weights[:3], m.bias, m.on, m.reopen, m.low_min, m.row_mean)
    with pytest.raises(ValueError, match="reopen"):
        LabialModel(m.mean, m.scale, m.weights, m.bias, 0.2, 0.5, m.low_min, m.row_mean)
    doc = m.to_json()
    assert LabialModel.from_json(doc).to_json() == doc
    with pytest.raises(ValueError, match="version"):
        LabialModel.from_json({**doc, "version": 99})
    with pytest.raises(ValueError, match="other features"):
        LabialModel.from_json({**doc, "history": 3})


def test_frames_without_bands_get_no_probability() -> None:
    stage = LabialStage(labial.default_model(), 1, 24)
    fields = np.zeros((4, kernels.ELT_FIELDS))
    stage.push(fields, np.zeros((4, 0)))
    p = stage.probabilities(3, final=True)
    assert p.shape == (4,) and np.isnan(p).all()
