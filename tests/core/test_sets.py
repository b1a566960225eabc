"""Standard sets: every class, key and lip height gives valid weights and shapes."""

from __future__ import annotations

import itertools
import json
import math
from typing import Any

import numpy as np
import pytest

from lipstream.core import sets
from lipstream.core.errors import InvalidInput, LipstreamError
from lipstream.core.session import SETS_MANY_FROM, Session, SessionConfig

HEIGHTS = (0.0, 0.1, 0.25, 0.5, 0.74, 0.75, 0.9, 1.0)
CLASSES = (*sets.VISEMES, None)
GRID = list(itertools.product(CLASSES, sets.KEYS, HEIGHTS))


@pytest.mark.parametrize(("viseme", "key", "h"), GRID)
def test_every_set_is_valid_everywhere(viseme: str | None, key: int, h: float) -> None:
    f = sets.frame_fields(viseme, key, h, sets.DEFAULT_OUTPUTS)
    assert f["viseme"] == viseme
    oc = f["oculus"]
    assert tuple(oc) == sets.OCULUS_VISEMES
    assert all(w >= 0 for w in oc.values())
    assert math.isclose(sum(oc.values()), 1.0, abs_tol=1e-9)
    assert f["rhubarb"] in sets.RHUBARB_SHAPES
    ar = f["arkit"]
    assert tuple(ar) == sets.tables().arkit_names
    assert all(0.0 <= w <= 1.0 for w in ar.values())
    assert ar["mouthClose"] <= ar["jawOpen"]
    assert -1.0 <= f["mouth_form"] <= 1.0
    assert f["live2d"] == {"ParamMouthOpenY": h, "ParamMouthForm": f["mouth_form"]}


def test_tables_cover_every_class_and_the_required_names() -> None:
    t = sets.tables()
    for table in (t.oculus, t.rhubarb_by_key, t.arkit, t.form):
        assert set(table) == {*sets.VISEMES, sets.UNCLASSIFIED}
    required = {
        "jawOpen", "mouthClose", "mouthFunnel", "mouthPucker", "mouthStretchLeft",
        "mouthStretchRight", "mouthSmileLeft", "mouthSmileRight",
    }  # fmt: skip
    assert required <= set(t.arkit_names)
    assert len(sets.OCULUS_VISEMES) == 15


@pytest.mark.parametrize("viseme", [None, "neutral", "strongly_spread"])
@pytest.mark.parametrize("key", sets.KEYS)
def test_openness_trades_sil_for_aa(viseme: str | None, key: int) -> None:
    ws = [sets.oculus_weights(viseme, key, h) for h in HEIGHTS]
    aa = [w["aa"] for w in ws]
    sil = [w["sil"] for w in ws]
    assert aa == sorted(aa) and aa[-1] > aa[0]
    assert sil == sorted(sil, reverse=True) and sil[-1] < sil[0]
    jaw = [sets.arkit_weights(viseme, key, h)["jawOpen"] for h in HEIGHTS]
    assert jaw == sorted(jaw) and jaw[-1] > jaw[0]


def test_the_key_image_opens_the_mouth_too() -> None:
    for viseme in (None, "neutral", "rounded"):
        jaw = [sets.arkit_weights(viseme, k, 0.5)["jawOpen"] for k in sets.KEYS]
        assert jaw == sorted(jaw) and jaw[0] < jaw[-1]


def _top(d: dict[str, float]) -> str:
    return max(d, key=lambda k: d[k])


@pytest.mark.parametrize("key", sets.KEYS)
@pytest.mark.parametrize("h", HEIGHTS)
def test_classes_land_on_their_lip_shapes(key: int, h: float) -> None:
    assert _top(sets.oculus_weights("closed", key, h)) == "PP"
    assert sets.rhubarb_shape("closed", key, h) == "A"
    assert sets.oculus_weights("silent", key, h)["sil"] == 1.0
    assert sets.rhubarb_shape("silent", key, h) == "X"
    assert set(sets.arkit_weights("silent", key, h).values()) == {0.0}
    assert _top(sets.oculus_weights("tightly_spread", key, h)) == "FF"
    assert sets.rhubarb_shape("tightly_spread", key, h) == "G"
    assert _top(sets.oculus_weights("tightly_rounded", key, h)) == "ou"
    assert sets.rhubarb_shape("tightly_rounded", key, h) == "F"
    rounded = sets.arkit_weights("tightly_rounded", key, h)
    spread = sets.arkit_weights("spread", key, h)
    assert rounded["mouthPucker"] > spread["mouthPucker"]
    assert spread["mouthSmileLeft"] > rounded["mouthSmileLeft"]
    assert spread["mouthStretchRight"] > rounded["mouthStretchRight"]


def test_mouth_form_runs_from_rounded_to_spread() -> None:
    f = {v: sets.mouth_form(v) for v in sets.VISEMES}
    assert f["tightly_rounded"] == -1.0 and f["strongly_spread"] == 1.0
    assert f["tightly_rounded"] < f["rounded"] < f["neutral"] < f["spread"]
    assert f["strongly_rounded"] < 0 < f["tightly_spread"]
    assert sets.mouth_form(None) == 0.0


def test_without_a_class_the_key_image_decides() -> None:
    t = sets.tables()
    wide = t.wide_lip_height
    assert sets.rhubarb_shape(None, 0, 1.0) == "X"
    assert sets.rhubarb_shape(None, 1, 0.5) == "B"
    assert sets.rhubarb_shape(None, 2, wide - 0.01) == "C"
    assert sets.rhubarb_shape(None, 2, wide) == "D"
    assert sets.rhubarb_shape(None, 1, 1.0) == "B"  # wide only for the open key image
    assert sets.oculus_weights(None, 0, 0.0)["sil"] == 1.0


def test_outputs_choose_the_fields() -> None:
    assert sets.frame_fields("rounded", 2, 0.5, frozenset()) == {}
    assert sets.frame_fields("rounded", 2, 0.5, frozenset({"key", "lip_height"})) == {}
    got = sets.frame_fields("rounded", 2, 0.5, frozenset({"rhubarb", "viseme"}))
    assert list(got) == ["viseme", "rhubarb"]
    everything = sets.frame_fields("rounded", 2, 0.5, sets.DEFAULT_OUTPUTS)
    assert list(everything) == [o for o in sets.OUTPUTS if o not in sets.FRAME_OUTPUTS]


def test_lip_height_is_clipped() -> None:
    assert sets.frame_fields(None, 2, 1.7, sets.DEFAULT_OUTPUTS) == sets.frame_fields(
        None, 2, 1.0, sets.DEFAULT_OUTPUTS
    )
    assert sets.oculus_weights("neutral", 0, -0.3) == sets.oculus_weights("neutral", 0, 0.0)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("round", 1, 0.5, sets.DEFAULT_OUTPUTS), "viseme='round'"),
        (("rounded", 3, 0.5, sets.DEFAULT_OUTPUTS), "key=3"),
        (("rounded", True, 0.5, sets.DEFAULT_OUTPUTS), "key=True"),
        (("rounded", 1, math.nan, sets.DEFAULT_OUTPUTS), "lip_height=nan"),
        (("rounded", 1, 0.5, frozenset({"oculus", "visemes"})), "visemes"),
    ],
)
def test_bad_values_are_named(args: tuple[object, ...], needle: str) -> None:
    with pytest.raises(InvalidInput, match=needle.replace("(", r"\(")):
        sets.frame_fields(*args)  # type: ignore[arg-type]


def test_parse_outputs() -> None:
    assert sets.parse_outputs(["key", " oculus ", ""]) == {"key", "oculus"}
    with pytest.raises(InvalidInput, match="jaw"):
        sets.parse_outputs(["jaw"])


def test_a_broken_table_is_our_bug(monkeypatch: pytest.MonkeyPatch) -> None:
    real = sets._load

    def broken(name: str) -> object:
        data = real(name)
        if name == sets.DATA_FILES["oculus"]:
            data["classes"]["neutral"]["high"] = {"aa": 0.5}  # sums to 0.5
        return data

    sets.tables.cache_clear()
    monkeypatch.setattr(sets, "_load", broken)
    try:
        with pytest.raises(LipstreamError, match=r"sets_oculus\.json: neutral"):
            sets.tables()
    finally:
        monkeypatch.undo()
        sets.tables.cache_clear()
    assert sets.tables().oculus  # the real tables load again


def test_frame_fields_many_equals_frame_fields() -> None:
    """The array form gives the same JSON, character for character, for every class
    (and none), key and lip height on a 4-decimal grid (every third step: the rounding
    halves of the weights included), and for a run of real-looking frames."""

    outputs = sets.DEFAULT_OUTPUTS - sets.FRAME_OUTPUTS
    lips = [round(i * 1e-4, 4) for i in range(0, 10001, 3)] + [1.0, 0.5, 0.0]
    items = [(v, k, h) for v in (*sets.VISEMES, None) for k in sets.KEYS for h in lips]
    got = sets.frame_fields_many(items, outputs)
    ref = [sets.frame_fields(v, k, h, outputs) for v, k, h in items]
    assert json.dumps(got) == json.dumps(ref)
    for chosen in (frozenset({"oculus"}), frozenset({"arkit", "viseme"}), frozenset()):
        assert sets.frame_fields_many(items[:500], chosen) == [
            sets.frame_fields(v, k, h, chosen) for v, k, h in items[:500]
        ]
    assert sets.frame_fields_many([], outputs) == []
    with pytest.raises(InvalidInput, match="key=3"):
        sets.frame_fields_many([("closed", 0, 0.1), ("closed", 3, 0.1)], outputs)
    with pytest.raises(InvalidInput, match="lip_height=nan"):
        sets.frame_fields_many([("closed", 0, math.nan)], outputs)


def test_round_many_is_pythons_round() -> None:
    """Including the values numpy's rint(x · 10⁴) / 10⁴ rounds otherwise."""

    rng = np.random.default_rng(3)
    x = np.concatenate([rng.random(100_000), np.arange(20001) / 20000.0, -rng.random(1000)])
    want = [round(v, 4) for v in x.tolist()]
    assert [repr(v) for v in sets._round_many(x).tolist()] == [repr(v) for v in want]
    naive = (np.rint(x * 1e4) / 1e4).tolist()
    assert naive != want  # the case the fallback is there for exists on these values


# ------------------------------------------------------------ against a plain reference
def reference_fields(
    viseme: str | None, key: int, lip_height: float, outputs: frozenset[str]
) -> dict[str, Any]:
    """frame_fields as first written: whole weight vectors, Python's round on each,
    straight from the tables (what the sparse, remembered form must equal bit for bit)."""
    t = sets.tables()
    row = sets.UNCLASSIFIED if viseme is None else viseme
    h = min(1.0, max(0.0, float(lip_height)))
    o = sets.KEY_BLEND * key / (len(sets.KEYS) - 1) + (1.0 - sets.KEY_BLEND) * h
    out: dict[str, Any] = {}
    if "viseme" in outputs:
        out["viseme"] = viseme
    if "oculus" in outputs:
        low, high = t.oculus[row]
        r = [round((1.0 - o) * a + o * b, 4) for a, b in zip(low, high, strict=True)]
        top = r.index(max(r))
        r[top] = round(r[top] + (1.0 - sum(r)), 4)
        out["oculus"] = dict(zip(sets.OCULUS_VISEMES, r, strict=True))
    if "rhubarb" in outputs:
        wide = key == 2 and h >= t.wide_lip_height and row in t.rhubarb_wide
        out["rhubarb"] = t.rhubarb_wide[row] if wide else t.rhubarb_by_key[row][key]
    if "arkit" in outputs:
        w = [min(1.0, max(0.0, base + gain * o)) for base, gain in t.arkit[row]]
        w = [0.0 if v == 0.0 else v for v in w]  # −0.0 → 0.0
        close, jaw = t.arkit_names.index("mouthClose"), t.arkit_names.index("jawOpen")
        w[close] = min(w[close], w[jaw])
        out["arkit"] = dict(zip(t.arkit_names, [round(v, 4) for v in w], strict=True))
    if "mouth_form" in outputs:
        out["mouth_form"] = t.form[row]
    if "live2d" in outputs:
        out["live2d"] = {"ParamMouthOpenY": round(h, 4), "ParamMouthForm": t.form[row]}
    return out


def exact(x: object) -> str:
    """A form that tells apart what == does not: 0.0 / −0.0, 1 / 1.0 / True, key order."""
    return repr(x)


SUBSETS = [
    frozenset(c)
    for n in range(len(sets.OUTPUTS) + 1)
    for c in itertools.combinations(sets.OUTPUTS, n)
]


def test_frame_fields_equal_the_plain_reference() -> None:
    """Every class (and none), key, lip height on the 4-decimal grid (every 7th step)
    and off it, every subset of the outputs: the same dicts as the reference, key order
    and float bits included; the second time (remembered) too."""
    rng = np.random.default_rng(13)
    grid = [round(i * 1e-4, 4) for i in range(0, 10001, 7)] + [1.0, 0.5, 0.0, -0.0]
    off = [*rng.uniform(-0.3, 1.3, 300).tolist(), 1e-300, 0.99995, 0.00005, 2.0, -5.0]
    everything = sets.DEFAULT_OUTPUTS - sets.FRAME_OUTPUTS
    sets.clear_memo()
    for _ in range(2):
        for v in CLASSES:
            for k in sets.KEYS:
                for h in grid + off:
                    got = sets.frame_fields(v, k, h, everything)
                    assert exact(got) == exact(reference_fields(v, k, h, everything)), (v, k, h)
    for chosen in SUBSETS:
        for _ in range(40):
            v, k = CLASSES[rng.integers(len(CLASSES))], int(rng.integers(3))
            h = round(float(rng.random()), 4) if rng.random() < 0.7 else float(rng.random())
            for _ in range(2):
                got = sets.frame_fields(v, k, h, chosen)
                assert exact(got) == exact(reference_fields(v, k, h, chosen)), (v, k, h, chosen)
    assert len(sets._memo) <= sets.MEMO_SIZE


def test_remembered_fields_are_the_callers_own() -> None:
    """Changing a returned dict (or its weight dicts) changes no later result, and a
    remembered result never answers arguments that differ only in type."""
    everything = sets.DEFAULT_OUTPUTS - sets.FRAME_OUTPUTS
    first = sets.frame_fields("rounded", 2, 0.5, everything)
    want = exact(first)
    first["oculus"]["oh"] = 7.0
    first["arkit"].clear()
    first["live2d"]["ParamMouthOpenY"] = -1.0
    first["rhubarb"] = "Z"
    assert exact(sets.frame_fields("rounded", 2, 0.5, everything)) == want
    assert exact(sets.frame_fields("rounded", 2, 0.5, everything)) == want
    with pytest.raises(InvalidInput, match="key=True"):
        sets.frame_fields("rounded", True, 0.5, everything)  # == 1, remembered for 1
    assert exact(sets.frame_fields("rounded", np.int64(2), 0.5, everything)) == want
    assert exact(sets.frame_fields("rounded", 2, np.float64(0.5), everything)) == want
    assert exact(sets.frame_fields("rounded", 2, 0.5, set(everything))) == want  # type: ignore[arg-type]
    with pytest.raises(InvalidInput, match="outputs"):
        sets.frame_fields("rounded", 2, 0.5, frozenset({"oculus", "bogus"}))
    with pytest.raises(InvalidInput, match="viseme"):
        sets.frame_fields(["rounded"], 2, 0.5, everything)  # type: ignore[arg-type]


def test_the_memo_is_bounded() -> None:
    everything = sets.DEFAULT_OUTPUTS - sets.FRAME_OUTPUTS
    for i in range(sets.MEMO_SIZE + 10):
        sets.frame_fields("neutral", 1, i / (sets.MEMO_SIZE + 10), everything)
        assert len(sets._memo) <= sets.MEMO_SIZE


def session_frames(x: np.ndarray, sr: int, step: int | None, outputs: frozenset[str]) -> list[str]:
    s = Session(SessionConfig(sample_rate=sr, outputs=outputs))
    pcm = np.round(x * 32767).astype("<i2").tobytes()
    step = len(pcm) if step is None else 2 * step
    frames = [f for i in range(0, len(pcm), step) for f in s.push(pcm[i : i + step])]
    frames += s.flush()
    for f in frames if "viseme" in outputs else ():
        # the fields the plain reference derives from the frame's own label
        want = reference_fields(f.extra["viseme"], f.key, f.lip_height, outputs)
        assert exact(f.extra) == exact(want), f
    return [exact(f.to_dict()) for f in frames]


def test_session_frames_are_the_same_for_any_push_size(
    natural_speech: tuple[np.ndarray, int],
) -> None:
    """A Session's frames, every field bit for bit, whatever the push size (one frame,
    a few or hundreds at a time: both ways of computing the sets), cold or remembered,
    and each frame's set fields are the plain reference's for its class, key and lip."""
    x, sr = natural_speech
    x = np.concatenate([x, x[::-1], x])  # frames enough for the arrays (SETS_MANY_FROM)
    everything = sets.DEFAULT_OUTPUTS
    sets.clear_memo()
    whole = session_frames(x, sr, None, everything)
    assert len(whole) > SETS_MANY_FROM
    for step in (sr // 50, sr // 10, 4097, 7):
        assert session_frames(x, sr, step, everything) == whole, step
    sets.clear_memo()
    assert session_frames(x, sr, sr // 50, everything) == whole
    without_viseme = frozenset({"key", "oculus", "arkit", "lip_height"})
    assert session_frames(x, sr, sr // 50, without_viseme) == session_frames(
        x, sr, None, without_viseme
    )
