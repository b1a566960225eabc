"""Standard mouth-shape sets, derived per frame from (viseme class, key image, lip height,
mouth form).

Theory of operation
-------------------
A frame's mouth is known to the core as a lip-shape class (one of :data:`VISEMES`,
Loh & Shaharuddin's Fig. 17, or ``None`` when no classifier ran), the key image (0 closed,
1 partly open, 2 open), the continuous lip height (0..1) and the mouth form, −1 rounded …
+1 spread, heard in the audio (or ``None`` when the frame has none).  Avatars and
animation tools want the same mouth in their own vocabularies; :func:`frame_fields`
gives them all, as JSON fields to add to a frame of the ``lipstream analyze`` JSON:

==============  ====================================================================
output          field and meaning
==============  ====================================================================
``viseme``      ``"viseme"``: the class itself, or ``null`` when none is known
``oculus``      ``"oculus"``: the 15 Oculus/OpenXR viseme weights, summing to 1
``rhubarb``     ``"rhubarb"``: a Rhubarb / Preston Blair shape, ``"A"`` .. ``"H"``, ``"X"``
``arkit``       ``"arkit"``: ARKit mouth blendshape weights 0..1 (:data:`ARKIT_BLENDSHAPES`)
``mouth_form``  ``"mouth_form"``: the form, −1 rounded … +1 spread (Live2D ``ParamMouthForm``)
``live2d``      ``"live2d"``: ``{"ParamMouthOpenY": lip height, "ParamMouthForm": form}``
``key``,        already fields of every frame (:meth:`Frame.to_dict`); listed here so
``lip_height``  that ``--outputs`` can select or drop them
==============  ====================================================================

The width of the mouth comes from the form, its opening from the frame's *openness*
``o`` (:func:`openness`: the key image and the lip height), and the class adds only
what is neither: the consonant's own articulation.  The form is clipped to [−1, 1] and
rounded to :data:`WEIGHT_DECIMALS`; without one (``form=None``: an analyze JSON without
``mouth_form``, the reference filter) it is the class's form in ``sets_live2d.json``
(0 without a class), so a class alone still gives a whole mouth.

* ``mouth_form`` and Live2D's ``ParamMouthForm`` are the form; ``ParamMouthOpenY`` is
  the lip height.
* Oculus: ``sil`` and the consonant visemes (PP FF TH DD kk CH SS nn RR) are the
  class's, blended between its nearly closed and its open profile by ``o``; so is the
  class's *vowel mass*, which the form and ``o`` share among aa E ih oh ou (spread →
  ih, opening to E; rounded → ou, opening to oh; neutral → aa; ``vowels`` in
  ``sets_oculus.json``).  A rounded form never weighs E or ih, a spread one never oh or
  ou.
* ARKit: ``jawOpen`` and ``mouthLowerDown`` follow ``o`` (the same for every class, but
  a closure, an F/V and silence keep the jaw nearly shut); the width shapes follow the
  form alone (funnel and pucker for a rounded form, smile and stretch for a spread one,
  never both kinds); the class adds its own non-width shapes (the closure's
  ``mouthClose``/``mouthPress``, the F/V ``mouthRollLower`` and ``mouthUpperUp``).
* Rhubarb: the class's shape for the key image (a key-2 frame whose lip height reaches
  ``wide_lip_height`` may take the class's wide shape, C → D); closed (A), F/V (G) and
  idle (X) shapes stay; any other becomes F (puckered) for a clearly rounded form
  (≤ −0.5) and E for a rounded one (≤ −0.25), and a rounded class shape with a form
  that is not rounded becomes the neutral class's shape.

Without a viseme class (``viseme=None``: the classifier is not wired, or the
reference filter) every set uses the ``unclassified`` row, which knows only how open
the mouth is (and the form, if given): Oculus blends ``sil`` into the vowels, Rhubarb
shows X / B / C (D when wide) for keys 0 / 1 / 2, ARKit opens the jaw.  A lip closure
(p, b, m) and a pause cannot be told apart then: both are ``sil`` / ``X``.

The mapping tables are data: ``lipstream/data/sets_{oculus,rhubarb,arkit,live2d}.json``,
one row per class plus ``unclassified``, and each set's form section.  Everything here
is pure and deterministic; the tables are read once and validated.  :func:`frame_fields`
computes a row's nonzero table columns only and remembers its results (a bounded memo
shared by all sessions; the caller always gets its own dicts): the same floats, bit for
bit, as the whole vectors of :func:`frame_fields_many` (tests/core/test_sets.py).
"""

from __future__ import annotations

import itertools
import json
import math
import numbers
from bisect import bisect_right
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from lipstream.core.errors import InvalidInput, LipstreamError

#: The eight lip-shape classes of Loh & Shaharuddin (Fig. 17, columns A–H; docs/METHOD.md)
#: and ``silent``: the one definition (visemes.CLASSES and training/phones use it).
VISEMES: Final[tuple[str, ...]] = (
    "closed",
    "strongly_spread",
    "spread",
    "tightly_spread",
    "neutral",
    "strongly_rounded",
    "rounded",
    "tightly_rounded",
    "silent",
)
#: Table row used when no class is known.
UNCLASSIFIED: Final = "unclassified"
#: Names ``--outputs`` accepts, in the order fields appear in a frame.
OUTPUTS: Final[tuple[str, ...]] = (
    "key",
    "lip_height",
    "viseme",
    "oculus",
    "rhubarb",
    "arkit",
    "mouth_form",
    "live2d",
)
#: Outputs computed when none are chosen: all of them.
DEFAULT_OUTPUTS: Final[frozenset[str]] = frozenset(OUTPUTS)
#: Outputs that are fields of :meth:`Frame.to_dict` already (not added by this module).
FRAME_OUTPUTS: Final[frozenset[str]] = frozenset({"key", "lip_height"})
KEYS: Final[tuple[int, ...]] = (0, 1, 2)
OCULUS_VISEMES: Final[tuple[str, ...]] = (
    "sil", "PP", "FF", "TH", "DD", "kk", "CH", "SS", "nn", "RR", "aa", "E", "ih", "oh", "ou",
)  # fmt: skip
#: The vowel visemes, shared by the form (the last five of OCULUS_VISEMES).
OCULUS_VOWELS: Final[tuple[str, ...]] = OCULUS_VISEMES[-5:]
#: ``sil`` and the consonant visemes: the class's (the first ten of OCULUS_VISEMES).
OCULUS_CONSONANTS: Final[tuple[str, ...]] = OCULUS_VISEMES[:-5]
#: The column of a class profile that holds the class's vowel mass.
VOWEL: Final = "vowel"
#: Vowel visemes an anchor at a rounded form (≤ 0) may not weigh, and at a spread one (≥ 0).
SPREAD_VOWELS: Final[frozenset[str]] = frozenset({"E", "ih"})
ROUNDED_VOWELS: Final[frozenset[str]] = frozenset({"oh", "ou"})
RHUBARB_SHAPES: Final[tuple[str, ...]] = ("A", "B", "C", "D", "E", "F", "G", "H", "X")
#: Openness = KEY_BLEND · key/2 + (1 − KEY_BLEND) · lip_height: the key image (the
#: drawing the filter chose) and the continuous height count equally.
KEY_BLEND: Final = 0.5
#: Decimals of every weight in the JSON (the lip height has 4 too, Frame.to_dict), and of
#: the form the sets are computed from.
WEIGHT_DECIMALS: Final = 4
#: Tolerance when checking that a table profile sums to 1.
PROFILE_SUM_TOL: Final = 1e-6
DATA_FILES: Final[Mapping[str, str]] = {
    "oculus": "sets_oculus.json",
    "rhubarb": "sets_rhubarb.json",
    "arkit": "sets_arkit.json",
    "live2d": "sets_live2d.json",
}
ROWS: Final[tuple[str, ...]] = (*VISEMES, UNCLASSIFIED)
#: The ARKit form sides: the amount of a shape is max(0, side · form).
ARKIT_SIDES: Final[Mapping[str, int]] = {"rounded": -1, "spread": 1}


@dataclass(frozen=True, slots=True)
class Width:
    """One ARKit width shape: ``clip(ramp · (base + gain · o), 0, 1)``, ramp =
    ``max(0, (side · form − start) / span)`` (``span = 1 − start``)."""

    name: str
    side: int
    start: float
    span: float
    base: float
    gain: float


@dataclass(frozen=True, slots=True)
class Tables:
    """The validated mapping tables (one entry per row of :data:`ROWS`)."""

    #: row → (low profile, high profile), each a weight vector over OCULUS_CONSONANTS
    #: and then the vowel mass (11 columns).
    oculus: Mapping[str, tuple[tuple[float, ...], tuple[float, ...]]]
    #: The vowel anchors: their forms (−1 .. +1, increasing), the form to the next
    #: anchor, and per anchor the low and high profiles over OCULUS_VOWELS.
    vowel_forms: tuple[float, ...]
    vowel_span: tuple[float, ...]
    vowel_low: tuple[tuple[float, ...], ...]
    vowel_high: tuple[tuple[float, ...], ...]
    #: The vowels weighed between anchor i and i + 1, and at anchor i alone (a form on
    #: the anchor): the only ones :func:`frame_fields` computes.
    vowel_between: tuple[tuple[VowelColumn, ...], ...]
    vowel_at: tuple[tuple[VowelColumn, ...], ...]
    #: row → shape for key 0, 1, 2.
    rhubarb_by_key: Mapping[str, tuple[str, str, str]]
    #: row → shape replacing the key-2 shape when lip_height ≥ wide_lip_height.
    rhubarb_wide: Mapping[str, str]
    wide_lip_height: float
    #: Shapes the form never changes; (at_most, shape) in increasing at_most; the
    #: rounded shapes a form above every at_most replaces, by the shape of this row.
    rhubarb_keep: frozenset[str]
    rhubarb_rounded: tuple[tuple[float, str], ...]
    rhubarb_unrounded: frozenset[str]
    rhubarb_unrounded_row: str
    #: Rhubarb letter → Preston Blair name (Rhubarb's ``--datUsePrestonBlair``).
    preston_blair: Mapping[str, str]
    #: ARKit blendshape names, in output order.
    arkit_names: tuple[str, ...]
    #: row → (base, gain) per name of arkit_names (the opening's where the row lists
    #: none; (0, 0) for the width shapes).
    arkit: Mapping[str, tuple[tuple[float, float], ...]]
    #: The width shapes, rounded ones and spread ones, in arkit_names order.
    arkit_rounded: tuple[Width, ...]
    arkit_spread: tuple[Width, ...]
    #: The same as groups of one weight (a symmetric shape's Left and Right).
    arkit_rounded_groups: tuple[WidthGroup, ...]
    arkit_spread_groups: tuple[WidthGroup, ...]
    #: Indices of mouthClose and jawOpen in arkit_names (mouthClose ≤ jawOpen), if both.
    arkit_close_jaw: tuple[int, int] | None
    live2d_open: str
    live2d_form: str
    #: row → mouth form, −1 .. +1.
    form: Mapping[str, float]
    #: The tables as arrays, rows in ROWS order (for :func:`frame_fields_many`): Oculus
    #: low and high profiles (rows, 10) and vowel masses (rows,), the vowel anchors
    #: (anchors,) and (anchors, 5), ARKit base and gain (rows, names) and the width
    #: shapes per name (names,): side (0 for the others), start, span, base, gain.
    oculus_low: npt.NDArray[np.float64]
    oculus_high: npt.NDArray[np.float64]
    vowel_mass_low: npt.NDArray[np.float64]
    vowel_mass_high: npt.NDArray[np.float64]
    vowel_forms_array: npt.NDArray[np.float64]
    vowel_span_array: npt.NDArray[np.float64]
    vowel_low_array: npt.NDArray[np.float64]
    vowel_high_array: npt.NDArray[np.float64]
    arkit_base: npt.NDArray[np.float64]
    arkit_gain: npt.NDArray[np.float64]
    arkit_side: npt.NDArray[np.float64]
    arkit_start: npt.NDArray[np.float64]
    arkit_span: npt.NDArray[np.float64]
    arkit_wbase: npt.NDArray[np.float64]
    arkit_wgain: npt.NDArray[np.float64]
    #: The tables per row with their zero columns left out (for :func:`frame_fields`),
    #: and every weight 0.0 (OCULUS_VISEMES, arkit_names): templates, copied, never
    #: handed out.
    sparse: Mapping[str, Sparse]
    oculus_zero: dict[str, float]
    arkit_zero: dict[str, float]


@dataclass(frozen=True, slots=True)
class Sparse:
    """One row's Oculus and ARKit tables without the columns that are 0 in both of
    their profiles (an all-zero column's weight is 0.0 at every openness, exactly).

    ``oculus``: (name, low, high) of OCULUS_CONSONANTS; ``vowel``: the vowel mass's
    (low, high), None if both are 0; ``arkit``: (names, base, gain) of the non-width
    shapes, the names of one (base, gain) together (a symmetric shape's Left and Right
    are one weight), ``mouthClose`` and ``jawOpen`` always included, each alone, at the
    positions ``arkit_close_jaw`` (None: the table has not both).
    """

    oculus: tuple[tuple[str, float, float], ...]
    vowel: tuple[float, float] | None
    arkit: tuple[tuple[tuple[str, ...], float, float], ...]
    arkit_close_jaw: tuple[int, int] | None


#: A group of ARKit width shapes with one weight: (names, start, span, base, gain).
WidthGroup = tuple[tuple[str, ...], float, float, float, float]
#: The nonzero vowels of a span of the vowel anchors: (index in OCULUS_VOWELS, name, low
#: and high at its first anchor, low and high at its last).
VowelColumn = tuple[int, str, float, float, float, float]


def _load(name: str) -> Any:
    text = resources.files("lipstream").joinpath("data", name).read_text(encoding="utf-8")
    return json.loads(text)


def _bad(name: str, what: str) -> LipstreamError:
    return LipstreamError(f"lipstream/data/{name}: {what}")


def _rows(name: str, classes: Mapping[str, Any]) -> None:
    missing = [r for r in ROWS if r not in classes]
    extra = [r for r in classes if r not in ROWS]
    if missing or extra:
        raise _bad(name, f"rows missing {missing}, unknown {extra}")


def _profile(
    name: str, row: str, prof: Mapping[str, float], columns: tuple[str, ...]
) -> tuple[float, ...]:
    unknown = [v for v in prof if v not in columns]
    if unknown:
        raise _bad(name, f"{row}: unknown columns {unknown}, not in {columns}")
    vec = tuple(float(prof.get(v, 0.0)) for v in columns)
    if min(vec) < 0 or abs(sum(vec) - 1.0) > PROFILE_SUM_TOL:
        raise _bad(name, f"{row}: weights must be ≥ 0 and sum to 1, got {dict(prof)}")
    return vec


def _vowel_anchors(
    f: str, vw: Mapping[str, Any]
) -> tuple[tuple[float, ...], tuple[tuple[float, ...], ...], tuple[tuple[float, ...], ...]]:
    if tuple(vw["visemes"]) != OCULUS_VOWELS:
        raise _bad(f, f"vowels.visemes {vw['visemes']} != {OCULUS_VOWELS}")
    anchors = vw["anchors"]
    forms = tuple(float(a["form"]) for a in anchors)
    if (
        len(forms) < 2
        or forms[0] != -1.0
        or forms[-1] != 1.0
        or 0.0 not in forms
        or any(b <= a for a, b in itertools.pairwise(forms))
    ):
        raise _bad(f, f"vowel anchor forms must rise from -1 through 0 to 1, got {forms}")
    low, high = [], []
    for a in anchors:
        where = f"vowels at form {a['form']}"
        for prof in (a["low"], a["high"]):
            shown = {v for v, w in prof.items() if w}
            spread_shown = a["form"] <= 0 and shown & SPREAD_VOWELS
            if spread_shown or (a["form"] >= 0 and shown & ROUNDED_VOWELS):
                raise _bad(f, f"{where}: a rounded form weighs no E/ih, a spread one no oh/ou")
        low.append(_profile(f, where, a["low"], OCULUS_VOWELS))
        high.append(_profile(f, where, a["high"], OCULUS_VOWELS))
    return forms, tuple(low), tuple(high)


def _arkit_entries(
    f: str, row: str, entries: Mapping[str, Any], names: tuple[str, ...], symmetric: set[str]
) -> dict[str, Any]:
    """``entries`` with the symmetric names given as their Left and Right shapes."""
    out: dict[str, Any] = {}
    for k, v in entries.items():
        targets = [k + "Left", k + "Right"] if k in symmetric else [k]
        if any(t not in names for t in targets):
            raise _bad(f, f"{row}: unknown blendshape {k!r}")
        for t in targets:
            out[t] = v
    return out


def _form_table(f: str, l2: Mapping[str, Any]) -> dict[str, float]:
    _rows(f, l2["classes"])
    form = {r: float(v) for r, v in l2["classes"].items()}
    if any(not -1.0 <= v <= 1.0 or round(v, WEIGHT_DECIMALS) != v for v in form.values()):
        raise _bad(f, f"mouth forms must be in [-1, 1] with {WEIGHT_DECIMALS} decimals, got {form}")
    return form


@cache
def tables() -> Tables:
    """Read and validate the four data files (once); a bad table is our bug and raises."""
    f = DATA_FILES["oculus"]
    oc = _load(f)
    if tuple(oc["visemes"]) != OCULUS_VISEMES:
        raise _bad(f, f"visemes {oc['visemes']} != {OCULUS_VISEMES}")
    _rows(f, oc["classes"])
    columns = (*OCULUS_CONSONANTS, VOWEL)
    oculus = {
        r: (_profile(f, r, c["low"], columns), _profile(f, r, c["high"], columns))
        for r, c in oc["classes"].items()
    }
    vowel_forms, vowel_low, vowel_high = _vowel_anchors(f, oc["vowels"])
    vowel_span = tuple(b - a for a, b in itertools.pairwise(vowel_forms))

    f = DATA_FILES["rhubarb"]
    rh = _load(f)
    _rows(f, rh["classes"])
    by_key: dict[str, tuple[str, str, str]] = {}
    wide: dict[str, str] = {}
    for r, c in rh["classes"].items():
        shapes = list(c["key"]) + ([c["wide"]] if "wide" in c else [])
        if len(c["key"]) != len(KEYS) or any(s not in RHUBARB_SHAPES for s in shapes):
            raise _bad(f, f"{r}: need one shape of {RHUBARB_SHAPES} per key, got {c}")
        by_key[r] = (c["key"][0], c["key"][1], c["key"][2])
        if "wide" in c:
            wide[r] = c["wide"]
    pb = dict(rh["preston_blair"]["names"])
    if sorted(pb) != sorted(RHUBARB_SHAPES):
        raise _bad(f, f"preston_blair names must cover {RHUBARB_SHAPES}")
    rf = rh["form"]
    keep = frozenset(rf["keep"])
    rounded = tuple((float(e["at_most"]), str(e["shape"])) for e in rf["rounded"])
    unrounded = frozenset(rf["unrounded"]["shapes"])
    unrounded_row = str(rf["unrounded"]["row"])
    used = {s for _, s in rounded} | keep | unrounded
    if (
        not used <= set(RHUBARB_SHAPES)
        or [a for a, _ in rounded] != sorted({a for a, _ in rounded})
        or any(a >= 0 for a, _ in rounded)
        or unrounded_row not in by_key
        or {*by_key[unrounded_row], wide.get(unrounded_row, "X")} & unrounded
    ):
        raise _bad(f, f"form: shapes of {RHUBARB_SHAPES}, at_most rising below 0, got {rf}")

    f = DATA_FILES["arkit"]
    ar = _load(f)
    names = tuple(ar["blendshapes"])
    symmetric = set(ar["symmetric"])
    _rows(f, ar["classes"])
    opening = _arkit_entries(f, "opening", ar["opening"], names, symmetric)
    width: dict[str, Width] = {}
    for side, sign in ARKIT_SIDES.items():
        for name, e in _arkit_entries(f, side, ar["form"][side], names, symmetric).items():
            start, (base, gain) = float(e["from"]), e["weight"]
            if not 0.0 <= start < 1.0 or name in width:
                raise _bad(f, f"form.{side}.{name}: from in [0, 1), one side only, got {e}")
            width[name] = Width(name, sign, start, 1.0 - start, float(base), float(gain))
    arkit: dict[str, tuple[tuple[float, float], ...]] = {}
    for r, c in ar["classes"].items():
        entries = {**opening, **_arkit_entries(f, r, c, names, symmetric)}
        if set(entries) & set(width):
            both = sorted(set(entries) & set(width))
            raise _bad(f, f"{r}: the width shapes {both} come from the form, not the class")
        arkit[r] = tuple(
            (float(entries[n][0]), float(entries[n][1])) if n in entries else (0.0, 0.0)
            for n in names
        )

    form = _form_table(DATA_FILES["live2d"], l2 := _load(DATA_FILES["live2d"]))

    close_jaw = (
        (names.index("mouthClose"), names.index("jawOpen"))
        if "mouthClose" in names and "jawOpen" in names
        else None
    )
    if close_jaw is not None and {names[i] for i in close_jaw} & set(width):
        raise _bad(DATA_FILES["arkit"], "mouthClose and jawOpen are not width shapes")
    no_width = Width("", 0, 0.0, 1.0, 0.0, 0.0)
    per_name = [width.get(n, no_width) for n in names]
    return Tables(
        oculus=oculus,
        vowel_forms=vowel_forms,
        vowel_span=vowel_span,
        vowel_low=vowel_low,
        vowel_high=vowel_high,
        vowel_between=tuple(
            _vowel_columns(vowel_low, vowel_high, i, i + 1) for i in range(len(vowel_forms) - 1)
        ),
        vowel_at=tuple(
            _vowel_columns(vowel_low, vowel_high, i, i) for i in range(len(vowel_forms))
        ),
        rhubarb_by_key=by_key,
        rhubarb_wide=wide,
        wide_lip_height=float(rh["wide_lip_height"]),
        rhubarb_keep=keep,
        rhubarb_rounded=rounded,
        rhubarb_unrounded=unrounded,
        rhubarb_unrounded_row=unrounded_row,
        preston_blair=pb,
        arkit_names=names,
        arkit=arkit,
        arkit_rounded=tuple(width[n] for n in names if n in width and width[n].side < 0),
        arkit_spread=tuple(width[n] for n in names if n in width and width[n].side > 0),
        arkit_rounded_groups=_width_groups(w for w in width.values() if w.side < 0),
        arkit_spread_groups=_width_groups(w for w in width.values() if w.side > 0),
        arkit_close_jaw=close_jaw,
        live2d_open=str(l2["open_parameter"]),
        live2d_form=str(l2["form_parameter"]),
        form=form,
        oculus_low=np.array([oculus[r][0][:-1] for r in ROWS]),
        oculus_high=np.array([oculus[r][1][:-1] for r in ROWS]),
        vowel_mass_low=np.array([oculus[r][0][-1] for r in ROWS]),
        vowel_mass_high=np.array([oculus[r][1][-1] for r in ROWS]),
        vowel_forms_array=np.array(vowel_forms),
        vowel_span_array=np.array(vowel_span),
        vowel_low_array=np.array(vowel_low),
        vowel_high_array=np.array(vowel_high),
        arkit_base=np.array([[b for b, _ in arkit[r]] for r in ROWS]).reshape(len(ROWS), -1),
        arkit_gain=np.array([[g for _, g in arkit[r]] for r in ROWS]).reshape(len(ROWS), -1),
        arkit_side=np.array([w.side for w in per_name], dtype=np.float64),
        arkit_start=np.array([w.start for w in per_name]),
        arkit_span=np.array([w.span for w in per_name]),
        arkit_wbase=np.array([w.base for w in per_name]),
        arkit_wgain=np.array([w.gain for w in per_name]),
        sparse={r: _sparse(oculus[r], arkit[r], names, close_jaw) for r in ROWS},
        oculus_zero=dict.fromkeys(OCULUS_VISEMES, 0.0),
        arkit_zero=dict.fromkeys(names, 0.0),
    )


def _sparse(
    oculus: tuple[tuple[float, ...], tuple[float, ...]],
    arkit: tuple[tuple[float, float], ...],
    names: tuple[str, ...],
    close_jaw: tuple[int, int] | None,
) -> Sparse:
    low, high = oculus
    oc = tuple(
        (n, a, b)
        for n, a, b in zip(OCULUS_CONSONANTS, low[:-1], high[:-1], strict=True)
        if a != 0 or b != 0
    )
    vowel = (low[-1], high[-1]) if low[-1] != 0 or high[-1] != 0 else None
    alone = close_jaw or ()
    groups: dict[tuple[Any, ...], list[str]] = {}
    for i, (b, g) in enumerate(arkit):
        if b != 0 or g != 0 or i in alone:
            groups.setdefault((i,) if i in alone else (b, g), []).append(names[i])
    ar = tuple((tuple(ns), *arkit[names.index(ns[0])]) for ns in groups.values())
    cj = None
    if close_jaw is not None:
        cj = (list(groups).index((close_jaw[0],)), list(groups).index((close_jaw[1],)))
    return Sparse(oculus=oc, vowel=vowel, arkit=ar, arkit_close_jaw=cj)


def _width_groups(width: Iterable[Width]) -> tuple[WidthGroup, ...]:
    """The width shapes with the same side and parameters as one weight (Left, Right)."""
    groups: dict[tuple[float, ...], list[str]] = {}
    for w in width:
        groups.setdefault((w.start, w.span, w.base, w.gain), []).append(w.name)
    return tuple((tuple(ns), k[0], k[1], k[2], k[3]) for k, ns in groups.items())


def _vowel_columns(
    low: tuple[tuple[float, ...], ...], high: tuple[tuple[float, ...], ...], i: int, j: int
) -> tuple[VowelColumn, ...]:
    """The vowels weighed at anchor ``i`` or ``j`` (the others are 0.0 between them)."""
    return tuple(
        (k, v, low[i][k], high[i][k], low[j][k], high[j][k])
        for k, v in enumerate(OCULUS_VOWELS)
        if low[i][k] or high[i][k] or low[j][k] or high[j][k]
    )


def parse_outputs(names: Iterable[str]) -> frozenset[str]:
    """Validate output names (e.g. from ``--outputs key,oculus``); unknown → InvalidInput."""
    chosen = frozenset(n.strip() for n in names if n.strip())
    unknown = sorted(chosen - DEFAULT_OUTPUTS)
    if unknown:
        raise InvalidInput(f"outputs {unknown} not in {OUTPUTS}")
    return chosen


def _check(viseme: str | None, key: int, lip_height: float) -> tuple[str, int, float]:
    """The table row, the key (an int) and the lip height clipped to [0, 1]; bad values
    → InvalidInput."""
    if viseme is not None and viseme not in VISEMES:
        raise InvalidInput(f"viseme={viseme!r} not in {VISEMES}")
    if isinstance(key, bool) or key not in KEYS:
        raise InvalidInput(f"key={key!r} not in {KEYS}")
    h = float(lip_height)
    if not math.isfinite(h):
        raise InvalidInput(f"lip_height={lip_height!r} is not finite")
    return (viseme if viseme is not None else UNCLASSIFIED), int(key), min(1.0, max(0.0, h))


def check_form(form: float | None) -> float | None:
    """The form the sets use: clipped to [−1, 1], rounded to :data:`WEIGHT_DECIMALS`
    (−0.0 as 0.0), or None; a value that is not a finite number → InvalidInput naming it."""
    if form is None:
        return None
    if type(form) is not float and (isinstance(form, bool) or not isinstance(form, numbers.Real)):
        raise InvalidInput(f"mouth_form={form!r} is not a number")
    x = float(form)
    if not math.isfinite(x):
        raise InvalidInput(f"mouth_form={form!r} is not finite")
    return round(min(1.0, max(-1.0, x)), WEIGHT_DECIMALS) + 0.0


def openness(key: int, lip_height: float) -> float:
    """How open the mouth is, 0..1: the key image and the lip height blended (:data:`KEY_BLEND`)."""
    return KEY_BLEND * key / (len(KEYS) - 1) + (1.0 - KEY_BLEND) * lip_height


#: openness() of each key image without its lip-height term, and that term's factor: the
#: same doubles openness() computes (KEY_BLEND · key / 2 and 1 − KEY_BLEND), so
#: ``_KEY_OPEN[key] + _LIP_OPEN * h`` is openness(key, h) bit for bit.
_KEY_OPEN: Final[tuple[float, ...]] = tuple(KEY_BLEND * k / (len(KEYS) - 1) for k in KEYS)
_LIP_OPEN: Final = 1.0 - KEY_BLEND


# The unchecked forms (row and key from _check, h clipped, f from check_form or the
# row's), shared by frame_fields, which checks its arguments once for all the sets.  They
# compute the weights of a row's nonzero columns only (Tables.sparse) and start from
# dicts of 0.0 for the others; this gives what the whole vectors of frame_fields_many
# give, exactly: an all-zero column's weight is (1 − o) · 0 + o · 0 = 0.0 (o in [0, 1]),
# which rounds to 0.0, adds nothing to the sum of the weights and is never the largest
# (the weights sum to 1).  Each float is computed by the same operations, in the same
# order, as there.
def _oculus(row: str, key: int, h: float, f: float) -> dict[str, float]:
    o = _KEY_OPEN[key] + _LIP_OPEN * h
    c = 1.0 - o
    t = tables()
    sp = t.sparse[row]
    # Rounded to WEIGHT_DECIMALS, the rounding residue onto the (first) largest weight.
    names = [name for name, _, _ in sp.oculus]
    r = [round(c * a + o * b, WEIGHT_DECIMALS) for _, a, b in sp.oculus]
    if sp.vowel is not None:
        mass = c * sp.vowel[0] + o * sp.vowel[1]
        # The vowel share at form f: between anchors i and i + 1, at x of the way,
        # (1 − x) · (c · low_i + o · high_i) + x · (c · low_i+1 + o · high_i+1); on an
        # anchor (x = 0) that is c · low_i + o · high_i exactly.  Vowels weighed at
        # neither anchor are 0.0 (frame_fields_many computes them: 0.0 too).
        forms = t.vowel_forms
        i = min(max(bisect_right(forms, f) - 1, 0), len(forms) - 2)
        x = (f - forms[i]) / t.vowel_span[i]
        if x == 0.0:
            for _, v, a, b, _, _ in t.vowel_at[i]:
                names.append(v)
                r.append(round(mass * (c * a + o * b), WEIGHT_DECIMALS))
        else:
            u = 1.0 - x
            for _, v, a, b, a2, b2 in t.vowel_between[i]:
                names.append(v)
                r.append(
                    round(mass * (u * (c * a + o * b) + x * (c * a2 + o * b2)), WEIGHT_DECIMALS)
                )
    top = max(r)
    i = r.index(top)
    r[i] = round(top + (1.0 - sum(r)), WEIGHT_DECIMALS)
    out = t.oculus_zero.copy()
    for name, w in zip(names, r, strict=True):
        out[name] = w
    return out


def _rhubarb(row: str, key: int, h: float, f: float) -> str:
    t = tables()
    if key == KEYS[-1] and h >= t.wide_lip_height and row in t.rhubarb_wide:
        shape = t.rhubarb_wide[row]
    else:
        shape = t.rhubarb_by_key[row][key]
    if shape in t.rhubarb_keep:
        return shape
    for at_most, rounded in t.rhubarb_rounded:
        if f <= at_most:
            return rounded
    if shape in t.rhubarb_unrounded:
        return _rhubarb(t.rhubarb_unrounded_row, key, h, 0.0)
    return shape


def _arkit(row: str, key: int, h: float, f: float) -> dict[str, float]:
    o = _KEY_OPEN[key] + _LIP_OPEN * h
    t = tables()
    sp = t.sparse[row]
    # base + gain · o clipped to [0, 1] (≤ 0, −0.0 included, gives 0.0 as max(0.0, v)).
    w = [base + gain * o for _, base, gain in sp.arkit]
    w = [0.0 if v <= 0.0 else (1.0 if v > 1.0 else v) for v in w]
    if sp.arkit_close_jaw is not None:
        close, jaw = sp.arkit_close_jaw
        w[close] = min(w[close], w[jaw])
    out = t.arkit_zero.copy()
    for (names, _, _), v in zip(sp.arkit, w, strict=True):
        v = round(v, WEIGHT_DECIMALS)
        for name in names:
            out[name] = v
    # The width: one side's shapes (the other side's are 0), ramped by the form's amount.
    if f == 0.0:
        return out
    amount, width = (-f, t.arkit_rounded_groups) if f < 0.0 else (f, t.arkit_spread_groups)
    for names, start, span, base, gain in width:
        ramp = (amount - start) / span
        if ramp > 0.0:
            v = ramp * (base + gain * o)
            v = round(0.0 if v <= 0.0 else (1.0 if v > 1.0 else v), WEIGHT_DECIMALS)
            for name in names:
                out[name] = v
    return out


def _row_form(row: str, form: float | None) -> float:
    return tables().form[row] if form is None else form


def oculus_weights(
    viseme: str | None, key: int, lip_height: float, form: float | None = None
) -> dict[str, float]:
    """The 15 Oculus/OpenXR viseme weights (all names, in OCULUS_VISEMES order; sum 1)."""
    fq = check_form(form)
    row, key, h = _check(viseme, key, lip_height)
    return _oculus(row, key, h, _row_form(row, fq))


def rhubarb_shape(
    viseme: str | None, key: int, lip_height: float, form: float | None = None
) -> str:
    """The Rhubarb / Preston Blair mouth shape letter, ``"A"`` .. ``"H"`` or ``"X"``."""
    fq = check_form(form)
    row, key, h = _check(viseme, key, lip_height)
    return _rhubarb(row, key, h, _row_form(row, fq))


def arkit_weights(
    viseme: str | None, key: int, lip_height: float, form: float | None = None
) -> dict[str, float]:
    """ARKit mouth blendshape weights 0..1, every name of the table, mouthClose ≤ jawOpen."""
    fq = check_form(form)
    row, key, h = _check(viseme, key, lip_height)
    return _arkit(row, key, h, _row_form(row, fq))


def mouth_form(
    viseme: str | None, key: int = 0, lip_height: float = 0.0, form: float | None = None
) -> float:
    """−1 (most rounded) … +1 (most spread), Live2D ``ParamMouthForm``: ``form`` (checked,
    clipped, rounded), or without one the class's (0 unclassified)."""
    fq = check_form(form)
    row, _, _ = _check(viseme, key, lip_height)
    return _row_form(row, fq)


#: :func:`frame_fields`' results by (viseme, key, lip height, form, outputs), the form as
#: :func:`check_form` gives it (the sets are computed from that).  Frames repeat (a pause
#: is ``("silent", 0, 0.0, None)`` frame after frame, and the lip height and the form
#: have 4 decimals), so many a frame's fields are a copy.  Shared by every session (the
#: tables are), and bounded: emptied when it holds MEMO_SIZE results (about 1.7 KB each
#: with every output, measured with tracemalloc: under 2 MB a process).
_memo: dict[tuple[str | None, int, float, float | None, frozenset[str]], dict[str, Any]] = {}
MEMO_SIZE: Final = 1024
#: The fields whose values are dicts (copied too: a caller may change what it is given).
_DICT_FIELDS: Final = ("oculus", "arkit", "live2d")


def clear_memo() -> None:
    """Forget every remembered result (benchmarks measuring one stream from cold)."""
    _memo.clear()


def _copied(fields: dict[str, Any]) -> dict[str, Any]:
    out = fields.copy()
    for name in _DICT_FIELDS:
        if name in out:
            out[name] = out[name].copy()
    return out


def frame_fields(
    viseme: str | None,
    key: int,
    lip_height: float,
    outputs: frozenset[str],
    form: float | None = None,
) -> dict[str, Any]:
    """The JSON fields to add to one frame for the requested ``outputs``.

    Args:
        viseme: the frame's class (one of :data:`VISEMES`) or ``None`` if unknown.
        key: the key image, 0 / 1 / 2.
        lip_height: 0..1 (clipped; must be finite).
        outputs: a subset of :data:`OUTPUTS`; ``key`` and ``lip_height`` add nothing
            (they are frame fields already).
        form: the heard mouth form, −1 rounded … +1 spread (clipped, rounded to
            :data:`WEIGHT_DECIMALS`; must be finite), or ``None``: the class's form.

    Returns:
        ``{"viseme": ..., "oculus": {...}, "rhubarb": "A", "arkit": {...},
        "mouth_form": f, "live2d": {...}}``, restricted to ``outputs``, in that order.
        The caller merges it into the frame dict.

    Raises:
        InvalidInput: an unknown output, viseme or key, a non-finite lip height or a
        form that is not a finite number.
    """
    fq = None if form is None else check_form(form)
    # Remembered for arguments of exactly these types only, so that an equal memo key
    # means equal arguments (True == 1 and 1 == 1.0; numpy scalars give numpy floats).
    memo_key = None
    if (
        type(key) is int
        and type(lip_height) is float
        and type(outputs) is frozenset
        and (viseme is None or type(viseme) is str)
    ):
        memo_key = (viseme, key, lip_height, fq, outputs)
        known = _memo.get(memo_key)
        if known is not None:
            return _copied(known)
    if not outputs <= DEFAULT_OUTPUTS:
        raise InvalidInput(f"outputs {sorted(outputs - DEFAULT_OUTPUTS)} not in {OUTPUTS}")
    row, key, h = _check(viseme, key, lip_height)
    t = tables()
    f = t.form[row] if fq is None else fq
    out: dict[str, Any] = {}
    if "viseme" in outputs:
        out["viseme"] = viseme
    if "oculus" in outputs:
        out["oculus"] = _oculus(row, key, h, f)
    if "rhubarb" in outputs:
        out["rhubarb"] = _rhubarb(row, key, h, f)
    if "arkit" in outputs:
        out["arkit"] = _arkit(row, key, h, f)
    if "mouth_form" in outputs:
        out["mouth_form"] = f
    if "live2d" in outputs:
        out["live2d"] = {t.live2d_open: round(h, WEIGHT_DECIMALS), t.live2d_form: f}
    if memo_key is None:
        return out
    if len(_memo) >= MEMO_SIZE:
        _memo.clear()
    _memo[memo_key] = out
    return _copied(out)


# ------------------------------------------------------------------ many frames at once
#: ``x · 10^WEIGHT_DECIMALS`` this close to a half is rounded exactly by
#: ``kernels.py_round`` (elsewhere ``rint`` gives Python's round()); far above the error of
#: ``x · 10^4`` in doubles (a few ulps).
_HALF_MARGIN = 1e-6
_ROW_INDEX: Final[Mapping[str, int]] = {r: i for i, r in enumerate(ROWS)}


def _frame_item(item: Sequence[Any]) -> tuple[str, int, float, float | None]:
    """One item of :func:`frame_fields_many` checked: (row, key, lip height, form)."""
    if len(item) == 3:
        v, k, h = item
        fq = None
    elif len(item) == 4:
        v, k, h, form = item
        fq = check_form(form)
    else:
        raise InvalidInput(f"a frame is (viseme, key, lip_height[, form]), got {item!r:.80}")
    row, k, h = _check(v, k, h)
    return row, k, h, fq


def kernel_tables() -> npt.NDArray[np.void]:
    """The tables as ``kernels.set_weights`` reads them: one record of named arrays,
    rows in :data:`ROWS` order (its dtype follows the tables' sizes); made once per
    :func:`tables`."""
    return _compiled()[1]


def _set_weights(frames: npt.NDArray[np.float64]) -> tuple[Any, Any]:
    """``kernels.set_weights`` of ``frames`` (n, 4) with the tables."""
    kernel, record = _compiled()
    out: tuple[Any, Any] = kernel(frames, record)
    return out


#: (tables(), their record, kernels.set_weights) once asked for: the engine's kernels
#: are imported on first use, not with this module (the protocol imports it and stays
#: free of numba).
_COMPILED: list[Any] = []


def _compiled() -> tuple[Any, npt.NDArray[np.void]]:
    t = tables()
    if not _COMPILED or _COMPILED[0] is not t:
        from lipstream.core.kernels import set_weights

        _COMPILED[:] = [t, _kernel_tables(t), set_weights]
    return _COMPILED[2], _COMPILED[1]


def _kernel_tables(t: Tables) -> npt.NDArray[np.void]:
    n_rows, n_cons = t.oculus_low.shape
    n_anchor, n_vowel = t.vowel_low_array.shape
    n_names = len(t.arkit_names)
    dtype = np.dtype(
        [
            ("key_open", np.float64, (len(KEYS),)),
            ("lip_open", np.float64),
            ("oculus_low", np.float64, (n_rows, n_cons)),
            ("oculus_high", np.float64, (n_rows, n_cons)),
            ("mass_low", np.float64, (n_rows,)),
            ("mass_high", np.float64, (n_rows,)),
            ("vowel_forms", np.float64, (n_anchor,)),
            ("vowel_span", np.float64, (n_anchor - 1,)),
            ("vowel_low", np.float64, (n_anchor, n_vowel)),
            ("vowel_high", np.float64, (n_anchor, n_vowel)),
            ("arkit_base", np.float64, (n_rows, n_names)),
            ("arkit_gain", np.float64, (n_rows, n_names)),
            ("arkit_side", np.int64, (n_names,)),
            ("arkit_start", np.float64, (n_names,)),
            ("arkit_span", np.float64, (n_names,)),
            ("arkit_wbase", np.float64, (n_names,)),
            ("arkit_wgain", np.float64, (n_names,)),
            ("close", np.int64),
            ("jaw", np.int64),
            ("scale", np.float64),
            ("half_margin", np.float64),
        ]
    )
    out = np.zeros(1, dtype)
    r = out[0]
    r["key_open"], r["lip_open"] = _KEY_OPEN, _LIP_OPEN
    r["oculus_low"], r["oculus_high"] = t.oculus_low, t.oculus_high
    r["mass_low"], r["mass_high"] = t.vowel_mass_low, t.vowel_mass_high
    r["vowel_forms"], r["vowel_span"] = t.vowel_forms_array, t.vowel_span_array
    r["vowel_low"], r["vowel_high"] = t.vowel_low_array, t.vowel_high_array
    r["arkit_base"], r["arkit_gain"] = t.arkit_base, t.arkit_gain
    r["arkit_side"], r["arkit_start"], r["arkit_span"] = t.arkit_side, t.arkit_start, t.arkit_span
    r["arkit_wbase"], r["arkit_wgain"] = t.arkit_wbase, t.arkit_wgain
    r["close"], r["jaw"] = t.arkit_close_jaw if t.arkit_close_jaw is not None else (-1, -1)
    r["scale"], r["half_margin"] = 10.0**WEIGHT_DECIMALS, _HALF_MARGIN
    return out


def frame_fields_many(
    frames: Sequence[tuple[str | None, int, float] | tuple[str | None, int, float, float | None]],
    outputs: frozenset[str],
) -> list[dict[str, Any]]:
    """:func:`frame_fields` for many ``(viseme, key, lip_height)`` or ``(viseme, key,
    lip_height, form)`` at once: the same dicts (the same floats, bit for bit), the
    Oculus and ARKit weights of all the frames in one compiled call
    (``kernels.set_weights``: :func:`frame_fields`' operations on whole table rows,
    rounded exactly as Python rounds), without its memo (tested against
    :func:`frame_fields`)."""
    if not outputs <= DEFAULT_OUTPUTS:
        raise InvalidInput(f"outputs {sorted(outputs - DEFAULT_OUTPUTS)} not in {OUTPUTS}")
    checked = [_frame_item(item) for item in frames]
    if not checked:
        return []
    t = tables()
    forms = [t.form[r] if fq is None else fq for r, _, _, fq in checked]
    viseme, oculus, rhubarb = "viseme" in outputs, "oculus" in outputs, "rhubarb" in outputs
    arkit, mouth_form, live2d = "arkit" in outputs, "mouth_form" in outputs, "live2d" in outputs
    oc: list[list[float]] = []
    ar: list[list[float]] = []
    if oculus or arkit:
        rows = [(_ROW_INDEX[r], k, h, f) for (r, k, h, _), f in zip(checked, forms, strict=True)]
        w_oc, w_ar = _set_weights(np.array(rows, dtype=np.float64))
        oc, ar = w_oc.tolist(), w_ar.tolist()
    o, fm, names = t.live2d_open, t.live2d_form, t.arkit_names
    out: list[dict[str, Any]] = []
    for i, ((row, k, h, _), f) in enumerate(zip(checked, forms, strict=True)):
        d: dict[str, Any] = {}  # (in OUTPUTS order, as frame_fields gives them)
        if viseme:
            d["viseme"] = frames[i][0]
        if oculus:
            d["oculus"] = dict(zip(OCULUS_VISEMES, oc[i], strict=True))
        if rhubarb:
            d["rhubarb"] = _rhubarb(row, k, h, f)
        if arkit:
            d["arkit"] = dict(zip(names, ar[i], strict=True))
        if mouth_form:
            d["mouth_form"] = f
        if live2d:
            d["live2d"] = {o: round(h, WEIGHT_DECIMALS), fm: f}
        out.append(d)
    return out
