"""D11, lip closures heard in the audio (``core/labial.py`` and the level rule's use of it)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from lipstream.core import formants, kernels, labial, lipheight
from lipstream.core.analyze import analyze_samples
from lipstream.core.labial import CompiledLabialStage, LabialModel, LabialStage
from lipstream.core.params import OFFLINE, Lookahead, make_params
from lipstream.core.pcm import Framer
from lipstream.core.session import output_frames
from lipstream.core.streaming import LimitedFilter
from lipstream.wavfile import read_wav

ROOT = Path(__file__).resolve().parents[2]


def _elt(x: np.ndarray, sr: int, fps: int = 24) -> list[lipheight.EltFrame]:
    p = make_params(sample_rate=sr, fps=fps)
    framer, tracker, elt = Framer(sr), lipheight.LipHeightTracker(p), lipheight.EltStage(p)
    out = []
    for final, w in ((False, framer.push(x)), (True, framer.flush())):
        feats = formants.analyse(w, sr, p.lpc_cutoff_hz, p.lpc_order)
        n_out = output_frames(framer.total, sr, p.fps) if final else None
        out += elt.push(tracker.push(feats), feats, final_total=n_out)
    return out


def _bands(part: list[lipheight.EltFrame]) -> np.ndarray:
    if not part:
        return np.zeros((0, 0))
    return np.array([f.bands for f in part], np.float64).reshape(len(part), -1)


def _probabilities(
    frames: list[lipheight.EltFrame],
    sizes: list[int],
    la: Lookahead,
    fps: int = 24,
    model: LabialModel | None = None,
) -> np.ndarray:
    stage = LabialStage(model or labial.default_model(), la, fps)
    got, i = [], 0
    for n in sizes:
        part = frames[i : i + n]
        i += n
        stage.push(lipheight.elt_fields(part), _bands(part))
        got.append(stage.probabilities(len(frames), final=False))
    got.append(stage.probabilities(len(frames), final=True))
    return np.concatenate(got)


def _compiled(
    frames: list[lipheight.EltFrame],
    sizes: list[int],
    la: Lookahead,
    fps: int = 24,
    model: LabialModel | None = None,
) -> np.ndarray:
    stage = CompiledLabialStage(model or labial.default_model(), la, fps)
    dest = np.zeros(len(frames) + 3)  # (and each probability written there too, from 2)
    got, i = [], 0
    for n in sizes:
        part = frames[i : i + n]
        i += n
        assert stage.next == sum(map(len, got))
        got.append(stage.push(lipheight.elt_fields(part), _bands(part), False, dest, -2))
        known = sum(map(len, got))
        assert np.isnan(dest[2 + known : 2 + i]).all()  # pushed, not known yet
    got.append(stage.flush(dest, -2))
    out = np.concatenate(got)
    assert dest[2 : 2 + len(frames)].tobytes() == out.tobytes()
    return out


def _splits(n: int, rng: np.random.Generator, most: int) -> list[int]:
    """Push sizes 1 .. most covering n frames."""
    sizes: list[int] = []
    while sum(sizes) < n:
        sizes.append(int(rng.integers(1, most + 1)))
    sizes[-1] -= sum(sizes) - n
    return sizes


@pytest.mark.parametrize("la", [0, 1, 3, OFFLINE])
def test_probabilities_do_not_depend_on_the_chunking(
    natural_speech: tuple[np.ndarray, int], la: Lookahead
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


#: Natural recordings (those of the golden frames: English at 16 and 48 kHz, Mandarin,
#: Japanese).
NATURAL = [
    ROOT / "training" / "data" / "natural" / path
    for path in (
        "mfa_tests/mfa_michael.wav",
        "praatio_bobby/bobby.wav",
        "charsiu_aishell3/SSB16240001_16k.wav",
        "object_teaching_ja/16_2_16k.wav",
    )
]


@pytest.mark.parametrize(
    ("la", "fps"), [(0, 24), (1, 24), (3, 24), (OFFLINE, 24), (1, 60), (1, 12)]
)
def test_the_compiled_stage_gives_the_plain_python_stages_bits(
    speech: tuple[np.ndarray, int], la: Lookahead, fps: int
) -> None:
    """``CompiledLabialStage`` (``kernels.labial_push``) is ``LabialStage``, the
    specification, frame for frame and bit for bit: on natural speech and on synthetic
    speech with digital silence (non-finite cues), whole, a frame at a time and in
    random pushes (up to a whole second), at other frame rates and look-aheads."""
    rng = np.random.default_rng(fps + (9 if la is OFFLINE else la))
    for x, sr in [read_wav(path) for path in NATURAL] + [speech]:
        frames = _elt(x, sr, fps)
        spec = _probabilities(frames, [len(frames)], la, fps)
        assert np.isfinite(spec).all()
        for sizes in ([len(frames)], [1] * len(frames), _splits(len(frames), rng, fps)):
            assert _compiled(frames, sizes, la, fps).tobytes() == spec.tobytes()


def test_the_compiled_stage_agrees_on_cues_that_are_not_finite() -> None:
    """Fields and bands with NaN and ±inf here and there (power at −inf dB, missing F1,
    NaN bands: the clamps, the maxima and the running mean's guard), and silent frames
    among them: the same bits as the specification."""
    rng = np.random.default_rng(11)
    n = 400
    fields = rng.normal(0.0, 20.0, (n, kernels.ELT_FIELDS))
    fields[:, kernels.E_F1] = rng.uniform(0.0, 4000.0, n)
    fields[:, kernels.E_SILENCE] = rng.random(n) < 0.3
    bands = rng.uniform(-4.0, 3.0, (n, formants.N_BANDS))
    odd = rng.random(fields.shape) < 0.05
    fields[odd] = rng.choice([np.nan, np.inf, -np.inf], int(odd.sum()))
    odd = rng.random(bands.shape) < 0.03
    bands[odd] = rng.choice([np.nan, np.inf, -np.inf], int(odd.sum()))
    bands[rng.random(n) < 0.05] = -np.inf  # no energy at all
    for la in (0, 1):
        spec = LabialStage(labial.default_model(), la, 24)
        compiled = CompiledLabialStage(labial.default_model(), la, 24)
        want, got, i = [], [], 0
        for size in _splits(n, rng, 6):
            spec.push(fields[i : i + size], bands[i : i + size])
            want.append(spec.probabilities(n, final=False))
            got.append(compiled.push(fields[i : i + size], bands[i : i + size]))
            i += size
        want.append(spec.probabilities(n, final=True))
        got.append(compiled.flush())
        w = np.concatenate(want)
        assert w.shape == (n,) and np.isfinite(w).all()
        assert np.concatenate(got).tobytes() == w.tobytes()


def test_the_compiled_stage_takes_the_model_given(natural_speech: tuple[np.ndarray, int]) -> None:
    x, sr = natural_speech
    frames = _elt(x, sr)
    m = labial.default_model()
    other = LabialModel(
        m.mean, m.scale, m.weights[::-1].copy(), -m.bias, m.on, m.reopen, m.low_min, -m.row_mean
    )
    sizes = _splits(len(frames), np.random.default_rng(5), 5)
    got = _compiled(frames, sizes, 1, model=other)
    assert got.tobytes() == _probabilities(frames, sizes, 1, model=other).tobytes()
    assert got.tobytes() != _compiled(frames, sizes, 1).tobytes()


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
    compiled = CompiledLabialStage(labial.default_model(), 1, 24)
    p = np.concatenate((compiled.push(fields, np.zeros((4, 0))), compiled.flush()))
    assert p.shape == (4,) and np.isnan(p).all()


def test_frames_without_bands_are_zeros_to_their_neighbours(
    natural_speech: tuple[np.ndarray, int],
) -> None:
    """A run of frames made by hand (no bands) in a stream: NaN for them, and the frames
    around them read zeros in their place, in both stages alike."""
    x, sr = natural_speech
    frames = _elt(x, sr)
    for k in range(10, 14):
        frames[k] = dataclasses.replace(frames[k], bands=np.zeros(0, np.float32))
    spec = LabialStage(labial.default_model(), 1, 24)
    compiled = CompiledLabialStage(labial.default_model(), 1, 24)
    want, got = [], []
    for part in (frames[:10], frames[10:14], frames[14:]):
        spec.push(lipheight.elt_fields(part), _bands(part))
        want.append(spec.probabilities(len(frames), final=False))
        got.append(compiled.push(lipheight.elt_fields(part), _bands(part)))
    want.append(spec.probabilities(len(frames), final=True))
    got.append(compiled.flush())
    w, g = np.concatenate(want), np.concatenate(got)
    assert np.isnan(w[10:14]).all() and np.isfinite(np.delete(w, range(10, 14))).all()
    assert g.tobytes() == w.tobytes()
