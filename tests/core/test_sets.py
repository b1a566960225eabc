"""Standard sets: every class, key and lip height gives valid weights and shapes."""

from __future__ import annotations

import itertools
import json
import math
from typing import Any

import numpy as np
import pytest

from lipstream.core import kernels, sets
from lipstream.core.errors import InvalidInput, LipstreamError
from lipstream.core.session import Session, SessionConfig

HEIGHTS = (0.0, 0.1, 0.25, 0.5, 0.74, 0.75, 0.9, 1.0)
CLASSES = (*sets.VISEMES, None)
GRID = list(itertools.product(CLASSES, sets.KEYS, HEIGHTS))
#: Heard mouth forms: none, the rounded and spread ends, the Rhubarb thresholds and the
#: vowel anchors, between them, off the 4-decimal grid and out of range (clipped).
FORMS = (None, -1.0, -0.8, -0.5, -0.3, -0.25, -0.1, 0.0, 0.1, 0.3, 0.5, 0.77, 1.0)
ODD_FORMS = (-0.0, -0.00004, 0.12345, 1.7, -3.0, np.float64(-0.4), np.float32(0.6), 1)
ROUNDING = ("mouthFunnel", "mouthPucker")
SPREADING = ("mouthSmileLeft", "mouthSmileRight", "mouthStretchLeft", "mouthStretchRight")


@pytest.mark.parametrize(("viseme", "key", "h"), GRID)
def test_every_set_is_valid_everywhere(viseme: str | None, key: int, h: float) -> None:
    for form in FORMS:
        f = sets.frame_fields(viseme, key, h, sets.DEFAULT_OUTPUTS, form)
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
        assert f["mouth_form"] == (sets.mouth_form(viseme) if form is None else form)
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


@pytest.mark.parametrize("viseme", [None, "neutral", "strongly_spread", "rounded"])
@pytest.mark.parametrize("key", sets.KEYS)
@pytest.mark.parametrize("form", [None, 0.0, -0.6, 0.6])
def test_openness_trades_sil_for_the_vowels(
    viseme: str | None, key: int, form: float | None
) -> None:
    """Whatever the width, opening the mouth moves weight from sil to the vowels and
    opens the jaw; with a neutral form the vowel is aa."""
    ws = [sets.oculus_weights(viseme, key, h, form) for h in HEIGHTS]
    vowels = [round(sum(w[v] for v in sets.OCULUS_VOWELS), 4) for w in ws]
    sil = [w["sil"] for w in ws]
    assert vowels == sorted(vowels) and vowels[-1] > vowels[0]
    assert sil == sorted(sil, reverse=True) and sil[-1] < sil[0]
    if form == 0.0 or (form is None and sets.mouth_form(viseme) == 0.0):
        assert [w["aa"] for w in ws] == vowels
    jaw = [sets.arkit_weights(viseme, key, h, form)["jawOpen"] for h in HEIGHTS]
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


# --------------------------------------------------------------- the heard mouth form
@pytest.mark.parametrize("viseme", CLASSES)
def test_a_rounded_form_is_never_spread(viseme: str | None) -> None:
    """No smile or stretch, no E or ih, with a rounded form; what is rounded grows with
    the rounding (and the vowels that carry it are the rounded ones, oh and ou)."""
    for key, h in itertools.product(sets.KEYS, HEIGHTS):
        funnel = []
        for form in (-0.05, -0.25, -0.5, -0.75, -1.0):
            ar = sets.arkit_weights(viseme, key, h, form)
            assert all(ar[n] == 0.0 for n in SPREADING), (viseme, key, h, form, ar)
            oc = sets.oculus_weights(viseme, key, h, form)
            assert oc["E"] == oc["ih"] == 0.0, (viseme, key, h, form, oc)
            funnel.append(ar["mouthFunnel"])
            if form <= -0.5:
                assert ar["mouthFunnel"] > 0.0 and ar["mouthPucker"] > 0.0
        assert funnel == sorted(funnel) and funnel[-1] > funnel[0]
        vowels = sets.oculus_weights(viseme, key, h, -1.0)
        if sum(vowels[v] for v in sets.OCULUS_VOWELS) > 0:
            assert vowels["ou"] + vowels["oh"] > vowels["aa"]


@pytest.mark.parametrize("viseme", CLASSES)
def test_a_spread_form_is_never_rounded(viseme: str | None) -> None:
    for key, h in itertools.product(sets.KEYS, HEIGHTS):
        smile = []
        for form in (0.05, 0.25, 0.5, 0.75, 1.0):
            ar = sets.arkit_weights(viseme, key, h, form)
            assert all(ar[n] == 0.0 for n in ROUNDING), (viseme, key, h, form, ar)
            oc = sets.oculus_weights(viseme, key, h, form)
            assert oc["oh"] == oc["ou"] == 0.0, (viseme, key, h, form, oc)
            assert sets.rhubarb_shape(viseme, key, h, form) not in ("E", "F")
            smile.append(ar["mouthSmileLeft"])
        assert smile == sorted(smile) and smile[-1] > smile[0]
        ar = sets.arkit_weights(viseme, key, h, 0.0)
        assert all(ar[n] == 0.0 for n in (*ROUNDING, *SPREADING))


def test_the_oculus_vowel_follows_form_and_openness() -> None:
    """Spread and close → ih, spread and open → E; rounded and close → ou, rounded and
    open → oh; neutral → aa (the vowel mass of the class, the consonants its own)."""

    def top_vowel(key: int, h: float, form: float) -> str:
        w = sets.oculus_weights(None, key, h, form)
        return max(sets.OCULUS_VOWELS, key=lambda v: w[v])

    assert top_vowel(1, 0.1, 1.0) == "ih" and top_vowel(2, 1.0, 0.5) == "E"
    assert top_vowel(1, 0.1, -1.0) == "ou" and top_vowel(2, 1.0, -0.5) == "oh"
    assert top_vowel(1, 0.3, 0.0) == top_vowel(2, 1.0, 0.0) == "aa"
    for v in sets.VISEMES:
        for form in (-1.0, 0.0, 1.0):
            got = sets.oculus_weights(v, 2, 0.8, form)
            plain = sets.oculus_weights(v, 2, 0.8)
            for k in sets.OCULUS_CONSONANTS:  # up to the rounding residue (onto the largest)
                assert math.isclose(got[k], plain[k], abs_tol=1.5e-4), (v, form, k)


@pytest.mark.parametrize("key", sets.KEYS)
@pytest.mark.parametrize("h", HEIGHTS)
def test_rhubarb_takes_the_rounding_from_the_form(key: int, h: float) -> None:
    for v in CLASSES:
        plain = {f: sets.rhubarb_shape(v, key, h, f) for f in (0.0, -0.25, -0.5, -1.0)}
        if plain[0.0] in ("A", "G", "X"):  # closed, F/V, idle: the class's
            assert set(plain.values()) == {plain[0.0]}, (v, plain)
            continue
        assert plain[-1.0] == plain[-0.5] == "F" and plain[-0.25] == "E", (v, plain)
        assert sets.rhubarb_shape(v, key, h, -0.2) == plain[0.0] not in ("E", "F")
    # the class's shape by key, with the wide rule, when the form is not rounded
    wide = sets.tables().wide_lip_height
    assert sets.rhubarb_shape("neutral", 2, wide, 0.5) == "D"
    assert sets.rhubarb_shape("spread", 1, 0.5, 1.0) == "B"
    # a rounded class shape with a form that is not rounded: the neutral class's
    assert sets.rhubarb_shape("rounded", 2, 0.5, 0.6) == sets.rhubarb_shape("neutral", 2, 0.5)
    assert sets.rhubarb_shape("tightly_rounded", 0, 0.1, 0.0) == "B"


@pytest.mark.parametrize(("viseme", "key", "h"), GRID)
def test_no_form_is_the_class_tables_form(viseme: str | None, key: int, h: float) -> None:
    """form=None: every set as with the class's own form (today's table value)."""
    everything = sets.DEFAULT_OUTPUTS - sets.FRAME_OUTPUTS
    table = sets.tables().form[sets.UNCLASSIFIED if viseme is None else viseme]
    got = sets.frame_fields(viseme, key, h, everything)
    assert exact(got) == exact(sets.frame_fields(viseme, key, h, everything, table))
    assert got["mouth_form"] == got["live2d"]["ParamMouthForm"] == table
    assert sets.mouth_form(viseme, key, h) == table


def test_live2d_and_mouth_form_carry_the_form() -> None:
    for form, want in [
        (-0.7, -0.7), (0.12346, 0.1235), (0.99996, 1.0), (1.7, 1.0), (-3.0, -1.0),
        (-0.0, 0.0), (-0.00004, 0.0), (np.float64(-0.4), -0.4), (1, 1.0),
    ]:  # fmt: skip
        f = sets.frame_fields("spread", 2, 0.61234, sets.DEFAULT_OUTPUTS, form)
        assert exact(f["mouth_form"]) == exact(want), form
        assert exact(f["live2d"]) == exact({"ParamMouthOpenY": 0.6123, "ParamMouthForm": want})
        assert exact(sets.mouth_form("spread", 2, 0.6, form)) == exact(want)
    # the class decides nothing of the width: any class, the same form, the same form
    assert {
        sets.frame_fields(v, 1, 0.4, sets.DEFAULT_OUTPUTS, -0.3)["mouth_form"] for v in CLASSES
    } == {-0.3}


@pytest.mark.parametrize(
    ("form", "needle"),
    [
        (math.nan, "mouth_form=nan"),
        (math.inf, "mouth_form=inf"),
        (-math.inf, "mouth_form=-inf"),
        (np.float64(math.nan), "mouth_form=.*nan"),
        ("0.5", "mouth_form='0.5'"),
        (True, "mouth_form=True"),
        ([0.5], r"mouth_form=\[0.5\]"),
    ],
)
def test_a_bad_form_is_named(form: object, needle: str) -> None:
    everything = sets.DEFAULT_OUTPUTS - sets.FRAME_OUTPUTS
    for call in (
        lambda: sets.frame_fields("rounded", 1, 0.5, everything, form),  # type: ignore[arg-type]
        lambda: sets.frame_fields_many([("rounded", 1, 0.5, form)], everything),  # type: ignore[list-item]
        lambda: sets.oculus_weights("rounded", 1, 0.5, form),  # type: ignore[arg-type]
        lambda: sets.rhubarb_shape(None, 1, 0.5, form),  # type: ignore[arg-type]
        lambda: sets.arkit_weights(None, 1, 0.5, form),  # type: ignore[arg-type]
        lambda: sets.mouth_form(None, 1, 0.5, form),  # type: ignore[arg-type]
    ):
        with pytest.raises(InvalidInput, match=needle):
            call()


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


def _break_neutral_high(data: dict[str, Any]) -> None:
    data["classes"]["neutral"]["high"] = {"vowel": 0.5}  # sums to 0.5


def _break_vowel_name(data: dict[str, Any]) -> None:
    data["classes"]["neutral"]["high"] = {"aa": 1.0}  # the form shares the vowels


def _break_rounded_anchor(data: dict[str, Any]) -> None:
    data["vowels"]["anchors"][1]["high"] = {"oh": 0.9, "E": 0.1}  # E at form −0.5


def _break_anchor_forms(data: dict[str, Any]) -> None:
    del data["vowels"]["anchors"][2]  # no anchor at 0: rounded and spread would mix


def _break_width_in_a_class(data: dict[str, Any]) -> None:
    data["classes"]["rounded"]["mouthPucker"] = [0.2, 0.1]


def _break_width_on_both_sides(data: dict[str, Any]) -> None:
    data["form"]["spread"]["mouthFunnel"] = {"from": 0.0, "weight": [0.1, 0.0]}


def _break_rhubarb_thresholds(data: dict[str, Any]) -> None:
    data["form"]["rounded"].reverse()


def _break_class_form(data: dict[str, Any]) -> None:
    data["classes"]["rounded"] = -1.5


@pytest.mark.parametrize(
    ("table", "breaking", "needle"),
    [
        ("oculus", _break_neutral_high, r"sets_oculus\.json: neutral"),
        ("oculus", _break_vowel_name, r"sets_oculus\.json: neutral: unknown columns \['aa'\]"),
        ("oculus", _break_rounded_anchor, r"sets_oculus\.json: vowels at form -0\.5"),
        ("oculus", _break_anchor_forms, r"sets_oculus\.json: vowel anchor forms"),
        ("arkit", _break_width_in_a_class, r"sets_arkit\.json: rounded: the width shapes"),
        ("arkit", _break_width_on_both_sides, r"sets_arkit\.json: form\.spread\.mouthFunnel"),
        ("rhubarb", _break_rhubarb_thresholds, r"sets_rhubarb\.json: form"),
        ("live2d", _break_class_form, r"sets_live2d\.json: mouth forms"),
    ],
)
def test_a_broken_table_is_our_bug(
    monkeypatch: pytest.MonkeyPatch, table: str, breaking: Any, needle: str
) -> None:
    real = sets._load

    def broken(name: str) -> object:
        data = real(name)
        if name == sets.DATA_FILES[table]:
            breaking(data)
        return data

    sets.tables.cache_clear()
    monkeypatch.setattr(sets, "_load", broken)
    try:
        with pytest.raises(LipstreamError, match=needle):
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


def test_frame_fields_many_equals_frame_fields_over_forms() -> None:
    """With heard forms: every class, key, a lip height every 0.0037, and forms on the
    4-decimal grid (every 0.0011), at the anchors and thresholds, off the grid and out of
    range, each with several classes, keys and heights; 3- and 4-tuples mixed;
    character for character."""
    outputs = sets.DEFAULT_OUTPUTS - sets.FRAME_OUTPUTS
    rng = np.random.default_rng(29)
    lips = [round(i * 1e-4, 4) for i in range(0, 10001, 37)] + [1.0]
    grid = [round(-1.0 + i * 1e-4, 4) for i in range(0, 20001, 11)]
    forms = [*FORMS, *ODD_FORMS, *grid, *rng.uniform(-1.2, 1.2, 200).tolist()]
    items: list[Any] = [
        (v, k, h, forms[j % len(forms)])
        for j, (v, k, h) in enumerate(
            (v, k, h) for v in (*sets.VISEMES, None) for k in sets.KEYS for h in lips
        )
    ]
    items += [
        (CLASSES[(j + d) % len(CLASSES)], (j + d) % 3, (0.0, 0.35, 0.8, 1.0)[(j + d) % 4], f)
        for d in range(6)
        for j, f in enumerate(forms)
    ]
    items += [(v, k, h) for v, k, h, _ in items[::7]]
    got = sets.frame_fields_many(items, outputs)
    ref = [sets.frame_fields(*item[:3], outputs, *item[3:]) for item in items]
    assert json.dumps(got) == json.dumps(ref)
    assert [repr(f["mouth_form"]) for f in got] == [repr(f["mouth_form"]) for f in ref]
    with pytest.raises(InvalidInput, match="mouth_form=nan"):
        sets.frame_fields_many([("closed", 0, 0.1, 0.5), ("closed", 0, 0.1, math.nan)], outputs)
    with pytest.raises(InvalidInput, match="viseme, key, lip_height"):
        sets.frame_fields_many([("closed", 0)], outputs)  # type: ignore[list-item]


def test_the_compiled_round_is_pythons_round() -> None:
    """``kernels.py_round`` (the sets' kernel rounds with it) is ``round(v, 4)``, bit for
    bit, including the values numpy's rint(x · 10⁴) / 10⁴ rounds otherwise: halves of
    the last decimal (exact ones such as 0.03125, and the doubles either side), the
    weights of a 4-decimal lip height, signed zeros."""

    rng = np.random.default_rng(3)
    halves = (np.arange(-10000, 10000) + 0.5) / 1e4
    x = np.concatenate(
        [
            rng.random(100_000),
            np.arange(20001) / 20000.0,
            -rng.random(1000),
            halves,
            np.nextafter(halves, 2.0),
            np.nextafter(halves, -2.0),
            0.03125 * np.arange(-32, 33),
            np.outer(np.arange(10001) / 2e4, [0.15, 0.35, 0.45]).ravel(),
            [0.0, -0.0, 1.0, -1.0],
        ]
    )
    want = [round(v, 4) for v in x.tolist()]
    scale, margin = 10.0**sets.WEIGHT_DECIMALS, sets._HALF_MARGIN
    got = [kernels.py_round(v, scale, margin) for v in x.tolist()]
    assert [repr(v) for v in got] == [repr(v) for v in want]
    naive = (np.rint(x * 1e4) / 1e4).tolist()
    assert naive != want  # the case the exact branch is there for exists on these values


# ------------------------------------------------------------ against a plain reference
def reference_fields(
    viseme: str | None,
    key: int,
    lip_height: float,
    outputs: frozenset[str],
    form: float | None = None,
) -> dict[str, Any]:
    """frame_fields written plainly: whole weight vectors, Python's round on each,
    straight from the tables (what the sparse, remembered form must equal bit for bit)."""
    t = sets.tables()
    row = sets.UNCLASSIFIED if viseme is None else viseme
    h = min(1.0, max(0.0, float(lip_height)))
    f = t.form[row] if form is None else round(min(1.0, max(-1.0, float(form))), 4) + 0.0
    o = sets.KEY_BLEND * key / (len(sets.KEYS) - 1) + (1.0 - sets.KEY_BLEND) * h
    c = 1.0 - o
    out: dict[str, Any] = {}
    if "viseme" in outputs:
        out["viseme"] = viseme
    if "oculus" in outputs:
        low, high = t.oculus[row]
        prof = [c * a + o * b for a, b in zip(low, high, strict=True)]
        forms = t.vowel_forms
        i = max(i for i in range(len(forms) - 1) if forms[i] <= f or i == 0)
        x = (f - forms[i]) / (forms[i + 1] - forms[i])
        share = [
            (1.0 - x) * (c * la + o * ha) + x * (c * lb + o * hb)
            for la, ha, lb, hb in zip(
                t.vowel_low[i], t.vowel_high[i], t.vowel_low[i + 1], t.vowel_high[i + 1],
                strict=True,
            )
        ]  # fmt: skip
        r = [round(w, 4) for w in prof[:-1] + [prof[-1] * p for p in share]]
        top = r.index(max(r))
        r[top] = round(r[top] + (1.0 - sum(r)), 4)
        out["oculus"] = dict(zip(sets.OCULUS_VISEMES, r, strict=True))
    if "rhubarb" in outputs:

        def by_key(row: str) -> str:
            wide = key == 2 and h >= t.wide_lip_height and row in t.rhubarb_wide
            return t.rhubarb_wide[row] if wide else t.rhubarb_by_key[row][key]

        shape = by_key(row)
        if shape not in ("A", "G", "X"):
            if f <= -0.5:
                shape = "F"
            elif f <= -0.25:
                shape = "E"
            elif shape in ("E", "F"):
                shape = by_key("neutral")
        out["rhubarb"] = shape
    if "arkit" in outputs:
        w = [min(1.0, max(0.0, base + gain * o)) for base, gain in t.arkit[row]]
        close, jaw = t.arkit_names.index("mouthClose"), t.arkit_names.index("jawOpen")
        w[close] = min(w[close], w[jaw])
        for s in (*t.arkit_rounded, *t.arkit_spread):
            ramp = max(0.0, (max(0.0, s.side * f) - s.start) / (1.0 - s.start))
            w[t.arkit_names.index(s.name)] = min(1.0, max(0.0, ramp * (s.base + s.gain * o)))
        w = [0.0 if v == 0.0 else v for v in w]  # −0.0 → 0.0
        out["arkit"] = dict(zip(t.arkit_names, [round(v, 4) for v in w], strict=True))
    if "mouth_form" in outputs:
        out["mouth_form"] = f
    if "live2d" in outputs:
        out["live2d"] = {"ParamMouthOpenY": round(h, 4), "ParamMouthForm": f}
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
    and float bits included; the second time (remembered) too. (The reference is a pure
    function: it is computed once per case, and both times are compared with it.)"""
    rng = np.random.default_rng(13)
    grid = [round(i * 1e-4, 4) for i in range(0, 10001, 7)] + [1.0, 0.5, 0.0, -0.0]
    off = [*rng.uniform(-0.3, 1.3, 300).tolist(), 1e-300, 0.99995, 0.00005, 2.0, -5.0]
    everything = sets.DEFAULT_OUTPUTS - sets.FRAME_OUTPUTS
    forms = [*FORMS, *ODD_FORMS, *rng.uniform(-1.1, 1.1, 50).tolist()]
    sets.clear_memo()
    wants: list[str] = []  # case j's reference, exact(), from the first time
    for again in (False, True):  # the first time, then remembered
        j = 0
        for v in CLASSES:
            for k in sets.KEYS:
                for h in grid + off:
                    fm = forms[j % len(forms)] if j % 3 else None
                    got = sets.frame_fields(v, k, h, everything, fm)
                    if not again:
                        wants.append(exact(reference_fields(v, k, h, everything, fm)))
                    assert exact(got) == wants[j], (v, k, h, fm)
                    j += 1
    for chosen in SUBSETS:
        for _ in range(40):
            v, k = CLASSES[rng.integers(len(CLASSES))], int(rng.integers(3))
            h = round(float(rng.random()), 4) if rng.random() < 0.7 else float(rng.random())
            fm = None if rng.random() < 0.3 else forms[rng.integers(len(forms))]
            want = exact(reference_fields(v, k, h, chosen, fm))
            for _ in range(2):
                got = sets.frame_fields(v, k, h, chosen, fm)
                assert exact(got) == want, (v, k, h, fm, chosen)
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
    # the form is part of what is remembered: each form its own fields, a form that
    # rounds the same its same fields, −0.0 the fields of 0.0 (whose mouth_form is 0.0)
    by_form = {fm: exact(sets.frame_fields("rounded", 2, 0.5, everything, fm)) for fm in FORMS}
    assert len(set(by_form.values())) == len(FORMS)  # None is the class's −0.7
    assert by_form[None] == want
    for fm in FORMS:
        assert exact(sets.frame_fields("rounded", 2, 0.5, everything, fm)) == by_form[fm]
    assert exact(sets.frame_fields("rounded", 2, 0.5, everything, -0.80001)) == by_form[-0.8]
    assert exact(sets.frame_fields("rounded", 2, 0.5, everything, -0.0)) == by_form[0.0]
    assert exact(sets.frame_fields("rounded", 2, 0.5, everything, np.float64(0.3))) == by_form[0.3]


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
        want = reference_fields(
            f.extra["viseme"], f.key, f.lip_height, outputs, f.extra.get("mouth_form")
        )
        assert exact(f.extra) == exact(want), f
    return [exact(f.to_dict()) for f in frames]


def test_session_frames_are_the_same_for_any_push_size(
    natural_speech: tuple[np.ndarray, int],
) -> None:
    """A Session's frames, every field bit for bit, whatever the push size (one frame,
    a few or a hundred at a time), cold or remembered, and each frame's set fields are
    the plain reference's for its class, key and lip."""
    x, sr = natural_speech
    x = np.concatenate([x, x[::-1], x])
    everything = sets.DEFAULT_OUTPUTS
    sets.clear_memo()
    whole = session_frames(x, sr, None, everything)
    assert len(whole) > 64
    for step in (sr // 50, sr // 10, 4097, 7):
        assert session_frames(x, sr, step, everything) == whole, step
    sets.clear_memo()
    assert session_frames(x, sr, sr // 50, everything) == whole
    without_viseme = frozenset({"key", "oculus", "arkit", "lip_height"})
    assert session_frames(x, sr, sr // 50, without_viseme) == session_frames(
        x, sr, None, without_viseme
    )
