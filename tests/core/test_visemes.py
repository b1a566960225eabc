"""Viseme classes (Loh & Shaharuddin, Fig. 17): known answers, key consistency, bounded state,
look-ahead-only use, chunk invariance, and the packaged model file."""

from __future__ import annotations

import dataclasses
import itertools
import json
from importlib import resources

import numpy as np
import pytest
from scipy.signal import butter, lfilter

from lipstream.core import formants, kernels, lipheight
from lipstream.core.analyze import analyze_samples
from lipstream.core.lipheight import EltFrame
from lipstream.core.params import OFFLINE, Params, make_params
from lipstream.core.pcm import Framer
from lipstream.core.session import output_frames
from lipstream.core.streaming import LimitedFilter
from lipstream.core.visemes import (
    _CUE_CONSTS,
    CLASSES,
    CLOSED,
    CUE_NAMES,
    CUE_VAR_MIN,
    FORM_DECIMALS,
    KEY_RULES,
    OPEN_CLASSES,
    SILENT,
    SpeakerNorm,
    VisemeModel,
    VisemeStage,
    apply_key_rules,
    apply_key_rules_many,
    default_model,
    frame_cues,
    geometry_mask,
    model_input,
    rules_record,
)

SR = 16000
SPREAD_CLASSES = {"strongly_spread", "spread", "tightly_spread"}
ROUND_CLASSES = {"strongly_rounded", "rounded", "tightly_rounded"}


def engine(
    x: np.ndarray,
    sr: int,
    chunk: int | None = None,
    lookahead_ms: float | None = None,
    offline: bool = False,
) -> tuple[list[tuple[EltFrame, int, float, str]], list[int]]:
    """Run the core stages with a VisemeStage as Session does; also record its held size."""
    p = make_params(sample_rate=sr, lookahead_ms=lookahead_ms)
    framer, tracker, elt = Framer(sr), lipheight.LipHeightTracker(p), lipheight.EltStage(p)
    la = OFFLINE if offline else p.lookahead_frames
    filt, stage = LimitedFilter(p, la), VisemeStage(p, la)
    out: list[tuple[EltFrame, int, float, str]] = []
    held: list[int] = []

    def feed(w: np.ndarray, final: bool) -> None:
        feats = formants.analyse(w, sr, p.lpc_cutoff_hz, p.lpc_order)
        n_out = output_frames(framer.total, sr, p.fps) if final else None
        for ef in elt.push(tracker.push(feats), feats, final_total=n_out):
            stage.observe(ef)
            for d in filt.push(ef):
                out.append((*d, stage.label(*d)))
                held.append(stage.held)
        if final:
            for d in filt.flush():
                out.append((*d, stage.label(*d)))

    step = x.size if chunk is None else chunk
    for i in range(0, x.size, step):
        feed(framer.push(x[i : i + step]), False)
    feed(framer.flush(), True)
    return out, held


def vowel(f1: float, f2: float, dur: float, f0: float = 120.0, sr: int = SR) -> np.ndarray:
    """A glottal pulse train through two resonators (F1, F2) and a weak F3 at 2.8 kHz."""
    n = int(dur * sr)
    src = np.zeros(n)
    src[:: int(sr / f0)] = 1.0
    y = src
    for f, bw in ((f1, 80.0), (f2, 100.0), (2800.0, 150.0)):
        r = np.exp(-np.pi * bw / sr)
        a = [1.0, -2 * r * np.cos(2 * np.pi * f / sr), r * r]
        y = lfilter([1.0 - r], a, y)
    return 0.3 * y / np.max(np.abs(y))


def noise(lo: float, hi: float, dur: float, level: float, seed: int = 0) -> np.ndarray:
    b, a = butter(4, [lo / (SR / 2), min(hi / (SR / 2), 0.99)], btype="band")
    x = lfilter(b, a, np.random.default_rng(seed).normal(size=int(dur * SR)))
    return level * x / np.max(np.abs(x))


def gap(dur: float) -> np.ndarray:
    return np.zeros(int(dur * SR))


def labels_between(out: list[tuple[EltFrame, int, float, str]], t0: float, t1: float) -> list[str]:
    return [lab for ef, _, _, lab in out if t0 <= ef.index / 24 < t1]


# ------------------------------------------------------------------------ model file
def test_packaged_model_is_small_and_matches_cues() -> None:
    res = resources.files("lipstream").joinpath("data", "viseme_model.json")
    raw = res.read_text(encoding="utf-8")
    assert len(raw.encode()) < 40_000
    d = json.loads(raw)
    assert tuple(d["classes"]) == CLASSES and tuple(d["cues"]) == CUE_NAMES
    m = default_model()
    assert m.w1.shape[0] == m.mean.shape[0] == len(m.context_24) * len(CUE_NAMES) + 4
    assert m.w2.shape[0] == len(m.experts) == len(d["experts"]) and m.w2.shape[2] == len(CLASSES)
    # one MLP, distilled from the product of experts on all and on parts of the speech
    assert len(m.experts) == 1 and m.experts[0].startswith("student of all + ")
    assert "natural" in m.experts[0]


def test_model_json_round_trip() -> None:
    m = default_model()
    again = VisemeModel.from_json(json.loads(json.dumps(m.to_json())))
    x = np.random.default_rng(1).normal(size=(5, m.mean.size)) * m.scale + m.mean
    np.testing.assert_allclose(again.logits(x), m.logits(x), atol=1e-6)
    with pytest.raises(ValueError, match="version"):
        VisemeModel.from_json({**m.to_json(), "version": -1})


# ------------------------------------------------------------------------ known answers
def test_digital_silence_is_silent() -> None:
    out, _ = engine(gap(1.0), SR)
    assert out and {lab for *_, lab in out} == {SILENT}


def test_labels_are_classes_and_cover_every_frame(speech: tuple[np.ndarray, int]) -> None:
    x, sr = speech
    out, _ = engine(x, sr)
    assert [ef.index for ef, *_ in out] == list(range(output_frames(x.size, sr, 24)))
    labs = {lab for *_, lab in out}
    assert labs <= set(CLASSES)
    assert len(labs - {SILENT}) >= 4  # real speech uses several shapes


def test_open_vowel_a_is_an_open_spread_or_neutral_shape() -> None:
    x = np.concatenate([gap(0.4), vowel(750, 1250, 0.5), gap(0.4)])
    out, _ = engine(x, SR)
    mid = labels_between(out, 0.55, 0.8)
    assert mid and all(lab in OPEN_CLASSES for lab in mid)


def test_i_is_spread_and_u_is_rounded() -> None:
    x = np.concatenate([gap(0.4), vowel(280, 2300, 0.5), gap(0.3), vowel(300, 750, 0.5), gap(0.4)])
    out, _ = engine(x, SR)
    i_labs = labels_between(out, 0.5, 0.85)
    u_labs = labels_between(out, 1.3, 1.65)
    assert sum(lab in SPREAD_CLASSES for lab in i_labs) > len(i_labs) / 2, i_labs
    assert sum(lab in ROUND_CLASSES for lab in u_labs) > len(u_labs) / 2, u_labs


# ------------------------------------------------------------------------ key consistency
def _frame(**kw: object) -> EltFrame:
    base = dict(
        index=0,
        height=0.0,
        closure=False,
        silence=False,
        period=0,
        f1=500.0,
        f2=1500.0,
        power_db=60.0,
        low_ratio=0.3,
        high_ratio=0.1,
    )
    base.update(kw)
    return EltFrame(**base)  # type: ignore[arg-type]


def test_key_rules() -> None:
    scores = np.zeros(len(CLASSES))
    scores[CLASSES.index("spread")] = 5.0
    scores[CLASSES.index(SILENT)] = 1.0
    rules = {"closure_key0": True, "silence_key0": True, "open_key2": True}
    # key 0 from a closure: closed or silent, whichever scores higher
    assert apply_key_rules(scores, _frame(closure=True), 0, rules) == SILENT
    scores[CLASSES.index(CLOSED)] = 2.0
    assert apply_key_rules(scores, _frame(closure=True), 0, rules) == CLOSED
    # key 0 without a closure flag (a valley): the model decides
    assert apply_key_rules(scores, _frame(), 0, rules) == "spread"
    # silence flag alone is enough for the silence rule
    assert apply_key_rules(scores, _frame(silence=True), 0, {"silence_key0": True}) == CLOSED
    assert apply_key_rules(scores, _frame(closure=True), 0, {"silence_key0": True}) == "spread"
    # key 2: never closed or silent
    scores[CLASSES.index(CLOSED)] = 9.0
    assert apply_key_rules(scores, _frame(), 2, rules) == "spread"
    assert apply_key_rules(scores, _frame(), 2, {}) == CLOSED


def test_engine_labels_agree_with_keys(speech: tuple[np.ndarray, int]) -> None:
    x, sr = speech
    out, _ = engine(x, sr)
    for ef, key, _, lab in out:
        if key == 0 and ef.silence:
            assert lab in (CLOSED, SILENT)
        if key == 2:
            assert lab in OPEN_CLASSES


# ------------------------------------------------------------------------ streaming
def test_chunk_invariance(speech: tuple[np.ndarray, int]) -> None:
    x, sr = speech
    whole, _ = engine(x, sr)
    for chunk in (1000, 161, 4097):
        part, _ = engine(x, sr, chunk=chunk)
        assert [(ef.index, lab) for ef, _, _, lab in part] == [
            (ef.index, lab) for ef, _, _, lab in whole
        ]


def test_bounded_state(speech: tuple[np.ndarray, int]) -> None:
    x, sr = speech
    long = np.concatenate([x] * 4)
    _, held = engine(long, sr, chunk=320)
    stage = VisemeStage(Params(), Params().lookahead_frames)
    assert held and max(held) <= stage.past + stage.reach + 2


def _elt_frames(x: np.ndarray, sr: int) -> list[EltFrame]:
    p = make_params(sample_rate=sr)
    framer, tracker, elt = Framer(sr), lipheight.LipHeightTracker(p), lipheight.EltStage(p)
    feats = formants.analyse(
        np.concatenate([framer.push(x), framer.flush()]), sr, p.lpc_cutoff_hz, p.lpc_order
    )
    return elt.push(tracker.push(feats), feats, final_total=output_frames(x.size, sr, p.fps))


@pytest.mark.parametrize("lookahead", [0, 1, 3])
def test_only_lookahead_frames_are_used(speech: tuple[np.ndarray, int], lookahead: int) -> None:
    """label(t) is the same whatever frames after t + lookahead hold, even when observe()
    has already seen them (the stage must not peek)."""
    x, sr = speech
    frames = _elt_frames(x, sr)
    cut = len(frames) // 2
    rng = np.random.default_rng(3)
    other = [
        dataclasses.replace(
            f,
            f1=float(rng.uniform(200, 900)),
            f2=float(rng.uniform(700, 2500)),
            power_db=f.power_db + 20.0,
            closure=not f.closure,
            bands=tuple(float(v) for v in rng.uniform(0, 8, len(f.bands))),
        )
        for f in frames[cut:]
    ]
    p = Params()
    a, b = VisemeStage(p, lookahead), VisemeStage(p, lookahead)
    for f in frames:
        a.observe(f)
    for f in frames[:cut] + other:
        b.observe(f)
    for f in frames[: cut - lookahead]:
        assert a.label(f, 1, 0.5) == b.label(f, 1, 0.5)


def test_offline_equals_streaming_beyond_model_reach(speech: tuple[np.ndarray, int]) -> None:
    """With the same keys, labels only depend on frames up to t + reach, so any look-ahead
    at least the model's reach (or OFFLINE) gives the same labels."""
    x, sr = speech
    frames = _elt_frames(x, sr)
    p = Params()
    ref = VisemeStage(p, OFFLINE)
    far = VisemeStage(p, 10)
    assert far.reach == ref.reach
    for f in frames:
        ref.observe(f)
        far.observe(f)
    assert [ref.label(f, 1, 0.5) for f in frames] == [far.label(f, 1, 0.5) for f in frames]


def test_cues_are_finite_for_odd_frames() -> None:
    odd = _frame(
        f1=float("nan"), f2=float("nan"), f0=float("nan"), bands=(), period=2, silence=True
    )
    v = frame_cues(odd, SpeakerNorm())
    assert v.shape == (len(CUE_NAMES),) and np.all(np.isfinite(v))


def _stage_cues(x: np.ndarray, sr: int) -> tuple[np.ndarray, np.ndarray]:
    """(normalised cues as the model reads them, raw cues) of every frame of ``x``."""
    frames = _elt_frames(x, sr)
    p = make_params(sample_rate=sr)
    served = VisemeStage(p, 1)
    raw = VisemeStage(p, 1, model=dataclasses.replace(default_model(), cue_mean=None))
    for st in (served, raw):
        for f in frames:
            st.observe(f)
        st._advance(len(frames))
    return served._cues, raw._cues


def test_speaker_normalisation_brings_a_child_and_a_deep_voice_together() -> None:
    """The same vowels said by a deep voice (F0 90 Hz) and a child (formants × 1.3, F0
    260 Hz): after the first second their normalised formant cues nearly coincide, where
    the raw ones stay a whole speaker apart."""
    seq = [(700, 1200), (300, 2300), (320, 800), (450, 1900), (480, 900)] * 3

    def say(scale: float, f0: float) -> np.ndarray:
        parts = [(vowel(scale * f1, scale * f2, 0.25, f0=f0), gap(0.08)) for f1, f2 in seq]
        return np.concatenate([x for pair in parts for x in pair])

    (zd, rd), (zc, rc) = _stage_cues(say(1.0, 90.0), SR), _stage_cues(say(1.3, 260.0), SR)
    n = min(len(zd), len(zc))
    late = slice(24, n)  # after the first second
    for name in ("lf1", "lf2"):
        k = CUE_NAMES.index(name)
        raw_gap = abs(np.mean(rc[late, k] - rd[late, k])) / np.std(rd[late, k])
        z_gap = abs(np.mean(zc[late, k] - zd[late, k]))
        assert raw_gap > 0.3 and z_gap < 0.25 * raw_gap, (name, z_gap, raw_gap)
    # and nothing is blown up: every z-score finite and within the variance floor's bound
    bound = 1.0 / np.sqrt(CUE_VAR_MIN) + 1.0
    assert np.all(np.isfinite(zd)) and np.abs(np.concatenate([zd, zc])).max() < 2 * bound


def cue_fields(ef: EltFrame) -> tuple[float, ...]:
    """One row of kernels.viseme_cues's per-frame input (its V_* columns)."""
    return (
        *(ef.power_db, ef.level_db, ef.floor_db, ef.f1, ef.f2, ef.low_ratio, ef.high_ratio),
        *(ef.voicing, ef.f0, float(ef.closure), float(ef.silence), float(ef.period)),
    )


class PlainStage(VisemeStage):
    """The stage's cue and model steps as first written: viseme_cues, CueNorm.push and a
    concatenation; model_input, VisemeModel.logits and apply_key_rules_many, one numpy
    operation at a time (the reference for the fused kernels.viseme_cues_z, viseme_z and
    viseme_labels path)."""

    def _advance(self, upto: int) -> None:
        run = [ef for ef in self._pending if ef.index <= upto]
        if not run:
            return
        self._pending = self._pending[len(run) :]
        cues = kernels.viseme_cues(
            np.array([cue_fields(ef) for ef in run]),
            np.array([ef.bands for ef in run], dtype=np.float64).reshape(len(run), -1),
            self._speaker,
            self._speaker_bands,
            _CUE_CONSTS,
            len(CUE_NAMES),
        )
        assert self._norm is not None
        cues = self._norm.push(cues, np.array([not ef.silence for ef in run]))
        if len(self._cues):
            self._cues = np.concatenate([self._cues, cues])
        else:
            self._cues, self._first = cues, run[0].index

    def plain(
        self, decided: list[tuple[EltFrame, int, float]]
    ) -> tuple[list[str], np.ndarray, np.ndarray]:
        for ef, _, _ in decided:
            self.observe(ef)
        self._advance(decided[-1][0].index + self.reach)
        ts = np.array([ef.index for ef, _, _ in decided], dtype=np.int64)
        keys = np.array([k for _, k, _ in decided], dtype=np.int64)
        x = model_input(
            self._cues,
            self._first,
            ts,
            self.offsets,
            self.reach,
            keys,
            np.array([lip for _, _, lip in decided]),
        )
        scores = self.model.logits(x)
        _, form = self.model.combine_with_form((x - self.model.mean) / self.model.scale)
        drop = min(len(self._cues), max(0, int(ts[-1]) + 1 - self.past - self._first))
        self._cues, self._first = self._cues[drop:], self._first + drop
        closure = np.array([ef.closure for ef, _, _ in decided])
        silence = np.array([ef.silence for ef, _, _ in decided])
        form = np.round(form, FORM_DECIMALS)
        ruled = scores + geometry_mask(form, keys)
        return apply_key_rules_many(ruled, closure, silence, keys, self.rules), scores, form


def test_label_many_equals_the_plain_model_step(natural_speech: tuple[np.ndarray, int]) -> None:
    """Labels, forms and scores of the fused path equal the plain numpy path's bit for
    bit, in batches of 1, 2, 3, 17 and 256 frames, with every key rule on and off; so do
    the cue rows held and the speaker and cue statistics."""
    x, sr = natural_speech
    pause = np.zeros(sr // 2)
    speech = np.concatenate([pause, x, pause, x, pause])
    decided = [(ef, k, round(lip, 4)) for ef, k, lip, _ in engine(speech, sr)[0]]
    assert any(ef.silence for ef, _, _ in decided) and not all(ef.silence for ef, _, _ in decided)
    p = make_params(sample_rate=sr)
    la = p.lookahead_frames
    for rules in (None, {"closure_key0": True, "silence_key0": False, "open_key2": False}):
        fused, scored, plain = (
            VisemeStage(p, la, rules=rules),
            VisemeStage(p, la, rules=rules),
            PlainStage(p, la, rules=rules),
        )
        sizes = itertools.cycle((1, 2, 3, 17, 256))
        i, n_labels = 0, 0
        while i < len(decided):
            batch = decided[i : i + next(sizes)]
            want, want_scores, want_form = plain.plain(batch)
            labels, form = fused.label_form_many(batch)
            assert labels == want
            assert form.tobytes() == want_form.tobytes()
            assert scored._scores_many(batch).tobytes() == want_scores.tobytes()
            i += len(batch)
            n_labels += len(set(want))
            for a in (fused, scored):
                assert a._first == plain._first
                assert a._cues.tobytes() == plain._cues.tobytes()
                assert a._speaker.tobytes() == plain._speaker.tobytes()
                assert a._norm is not None and plain._norm is not None
                assert a._norm.var.tobytes() == plain._norm.var.tobytes()
        assert n_labels > len(decided) // 10


def test_the_heard_form_is_spread_on_ee_and_rounded_on_oo(
    ee_oo: tuple[np.ndarray, int, int],
) -> None:
    """The mouth form follows the vowels of the stream: spread on [i], rounded on [u]."""
    x, sr, split = ee_oo
    frames = analyze_samples(x, sr).frames
    form = np.array([f.extra["mouth_form"] for f in frames])
    key = np.array([f.key for f in frames])
    sample = np.array([f.sample for f in frames])
    spoken = key > 0
    assert float(form[spoken & (sample < split)].mean()) >= 0.4
    assert float(form[spoken & (sample >= split)].mean()) <= -0.25
    assert np.all(np.abs(form) <= 1.0)


def test_class_form_and_key_describe_one_mouth(
    ee_oo: tuple[np.ndarray, int, int], natural_speech: tuple[np.ndarray, int]
) -> None:
    """No rounded class on a spread form, no spread class on a rounded one, closed and
    silent only with key 0; and the sets take their width from the form."""
    x, sr, _ = ee_oo
    for xs, rate in ((x, sr), natural_speech):
        for f in analyze_samples(xs, rate).frames:
            v, form = f.extra["viseme"], f.extra["mouth_form"]
            if form >= 0.25:
                assert v not in ROUND_CLASSES, (f.index, v, form)
            if form <= -0.25:
                assert v not in SPREAD_CLASSES, (f.index, v, form)
            if v in (CLOSED, SILENT):
                assert f.key == 0, (f.index, v, f.key)
            assert f.extra["live2d"]["ParamMouthForm"] == form
            if form <= -0.25:
                arkit = f.extra["arkit"]
                assert arkit["mouthSmileLeft"] == arkit["mouthStretchLeft"] == 0.0


def test_geometry_mask_rules_out_the_other_side() -> None:
    form = np.array([0.6, -0.6, 0.0, np.nan, 0.1])
    keys = np.array([1, 2, 0, 1, 0])
    m = geometry_mask(form, keys)
    ruled = [{CLASSES[j] for j in range(len(CLASSES)) if m[i, j] < 0} for i in range(5)]
    assert ruled[0] == ROUND_CLASSES | {CLOSED, SILENT}
    assert ruled[1] == SPREAD_CLASSES | {CLOSED, SILENT}
    assert ruled[2] == set() and ruled[4] == set()
    assert ruled[3] == {CLOSED, SILENT}


@pytest.mark.parametrize("has_form", [True, False])
def test_the_compiled_form_geometry_and_rules_are_numpys(has_form: bool) -> None:
    """``kernels.viseme_labels`` (the form's bias, gain, clip and ``np.round``, then
    :func:`geometry_mask`, the prior and the key rules) against those numpy steps, on
    random scores and raw forms: around the clip, on rounding halves, NaN; every key, flag
    and rule switch."""
    rng = np.random.default_rng(7)
    model = default_model()
    if not has_form:
        model = dataclasses.replace(model, form_w1=None, form_b1=None, form_w2=None)
    n, nc = 3000, len(CLASSES)
    out = rng.normal(0.0, 3.0, (n, nc))
    raw = rng.normal(0.0, 2.0, n)
    # forms that land on a half of the last decimal, or exactly on ±FORM_SIDE, ±1
    half = (rng.integers(-10000, 10000, n // 4) + 0.5) / 10.0**FORM_DECIMALS
    raw[: n // 4] = half / model.form_gain - model.form_b2
    raw[n // 4 : n // 4 + 4] = np.array([0.25, -0.25, 1.0, -1.0]) / model.form_gain - model.form_b2
    raw[rng.random(n) < 0.05] = np.nan
    meta = np.zeros((n, kernels.VISEME_META), np.int64)
    meta[:, kernels.M_INDEX] = np.arange(n)
    meta[:, kernels.M_KEY] = rng.integers(0, 3, n)
    meta[:, kernels.M_CLOSURE] = rng.random(n) < 0.3
    meta[:, kernels.M_SILENCE] = rng.random(n) < 0.3
    keys = meta[:, kernels.M_KEY]
    for rules in (
        KEY_RULES,
        {"closure_key0": True, "silence_key0": False, "open_key2": False},
        {"closure_key0": False, "silence_key0": False, "open_key2": True},
    ):
        form = raw.copy()
        if has_form:
            form += model.form_b2
            form *= model.form_gain
            np.clip(form, -1.0, 1.0, out=form)
        form = np.round(form, FORM_DECIMALS)
        scores = out + geometry_mask(form, keys) + model.log_prior
        want = apply_key_rules_many(
            scores, meta[:, kernels.M_CLOSURE] != 0, meta[:, kernels.M_SILENCE] != 0, keys, rules
        )
        got_out = out.copy()
        best, got_form = kernels.viseme_labels(
            got_out, model.log_prior, meta, raw, rules_record(rules, model)
        )
        assert [CLASSES[i] for i in best.tolist()] == want
        assert got_form.tobytes() == form.tobytes()
        assert got_out.tobytes() == scores.tobytes()
