"""Standard mouth-shape sets, derived per frame from (viseme class, key image, lip height).

Theory of operation
-------------------
A frame's mouth is known to the core as a lip-shape class (one of :data:`VISEMES`,
Loh & Shaharuddin's Fig. 17, or ``None`` when no classifier ran), the key image (0 closed,
1 partly open, 2 open) and the continuous lip height (0..1).  Avatars and animation
tools want the same mouth in their own vocabularies; :func:`frame_fields` gives them
all, as JSON fields to add to a frame of the ``lipstream analyze`` JSON:

==============  ====================================================================
output          field and meaning
==============  ====================================================================
``viseme``      ``"viseme"``: the class itself, or ``null`` when none is known
``oculus``      ``"oculus"``: the 15 Oculus/OpenXR viseme weights, summing to 1
``rhubarb``     ``"rhubarb"``: a Rhubarb / Preston Blair shape, ``"A"`` .. ``"H"``, ``"X"``
``arkit``       ``"arkit"``: ARKit mouth blendshape weights 0..1 (:data:`ARKIT_BLENDSHAPES`)
``mouth_form``  ``"mouth_form"``: −1 rounded … +1 spread (Live2D ``ParamMouthForm``)
``live2d``      ``"live2d"``: ``{"ParamMouthOpenY": lip height, "ParamMouthForm": form}``
``key``,        already fields of every frame (:meth:`Frame.to_dict`); listed here so
``lip_height``  that ``--outputs`` can select or drop them
==============  ====================================================================

The mapping tables are data: ``lipstream/data/sets_{oculus,rhubarb,arkit,live2d}.json``,
one row per class plus ``unclassified``.  Continuous sets are blended by the frame's
*openness* ``o`` (:func:`openness`), so a spoken vowel fades between its nearly closed
and its open profile (``aa`` against ``sil`` for the neutral class); the discrete
Rhubarb shape is looked up by key image, and a key-2 frame whose lip height reaches
``wide_lip_height`` may take the class's wide shape (C → D).

Without a viseme class (``viseme=None``: the classifier is not wired, or the
reference filter) every set uses the ``unclassified`` row, which knows only how open
the mouth is: Oculus blends ``sil`` into an ``aa``-dominated open vowel, Rhubarb shows
X / B / C (D when wide) for keys 0 / 1 / 2, ARKit opens the jaw, and the mouth form is
neutral (0).  A lip closure (p, b, m) and a pause cannot be told apart then: both are
``sil`` / ``X``.

Everything here is pure and deterministic; the tables are read once and validated.
:func:`frame_fields` computes a row's nonzero table columns only and remembers its
results (a bounded memo shared by all sessions; the caller always gets its own dicts):
the same floats, bit for bit, as the whole vectors (tests/core/test_sets.py).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from lipstream.core.errors import InvalidInput, LipstreamError

#: The eight lip-shape classes of Loh & Shaharuddin (Fig. 17, columns A–H; docs/METHOD.md)
#: and ``silent``: the one definition (visemes.CLASSES and bench/phones use it).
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
RHUBARB_SHAPES: Final[tuple[str, ...]] = ("A", "B", "C", "D", "E", "F", "G", "H", "X")
#: Openness = KEY_BLEND · key/2 + (1 − KEY_BLEND) · lip_height: the key image (the
#: drawing the filter chose) and the continuous height count equally.
KEY_BLEND: Final = 0.5
#: Decimals of every weight in the JSON (the lip height has 4 too, Frame.to_dict).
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


@dataclass(frozen=True, slots=True)
class Tables:
    """The validated mapping tables (one entry per row of :data:`ROWS`)."""

    #: row → (low profile, high profile), each a full weight vector in OCULUS_VISEMES order.
    oculus: Mapping[str, tuple[tuple[float, ...], tuple[float, ...]]]
    #: row → shape for key 0, 1, 2.
    rhubarb_by_key: Mapping[str, tuple[str, str, str]]
    #: row → shape replacing the key-2 shape when lip_height ≥ wide_lip_height.
    rhubarb_wide: Mapping[str, str]
    wide_lip_height: float
    #: Rhubarb letter → Preston Blair name (Rhubarb's ``--datUsePrestonBlair``).
    preston_blair: Mapping[str, str]
    #: ARKit blendshape names, in output order.
    arkit_names: tuple[str, ...]
    #: row → (base, gain) per name of arkit_names.
    arkit: Mapping[str, tuple[tuple[float, float], ...]]
    #: Indices of mouthClose and jawOpen in arkit_names (mouthClose ≤ jawOpen), if both.
    arkit_close_jaw: tuple[int, int] | None
    live2d_open: str
    live2d_form: str
    #: row → mouth form, −1 .. +1.
    form: Mapping[str, float]
    #: The tables as arrays, rows in ROWS order (for :func:`frame_fields_many`): Oculus
    #: low and high profiles (rows, 15), ARKit base and gain (rows, names).
    oculus_low: npt.NDArray[np.float64]
    oculus_high: npt.NDArray[np.float64]
    arkit_base: npt.NDArray[np.float64]
    arkit_gain: npt.NDArray[np.float64]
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

    ``oculus``: (name, low, high) in OCULUS_VISEMES order; ``arkit``: (name, base, gain)
    in ``arkit_names`` order, ``mouthClose`` and ``jawOpen`` always included, at the
    positions ``arkit_close_jaw`` (None: the table has not both).
    """

    oculus: tuple[tuple[str, float, float], ...]
    arkit: tuple[tuple[str, float, float], ...]
    arkit_close_jaw: tuple[int, int] | None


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


def _profile(name: str, row: str, prof: Mapping[str, float]) -> tuple[float, ...]:
    unknown = [v for v in prof if v not in OCULUS_VISEMES]
    if unknown:
        raise _bad(name, f"{row}: unknown visemes {unknown}")
    vec = tuple(float(prof.get(v, 0.0)) for v in OCULUS_VISEMES)
    if min(vec) < 0 or abs(sum(vec) - 1.0) > PROFILE_SUM_TOL:
        raise _bad(name, f"{row}: weights must be ≥ 0 and sum to 1, got {dict(prof)}")
    return vec


@cache
def tables() -> Tables:
    """Read and validate the four data files (once); a bad table is our bug and raises."""
    f = DATA_FILES["oculus"]
    oc = _load(f)
    if tuple(oc["visemes"]) != OCULUS_VISEMES:
        raise _bad(f, f"visemes {oc['visemes']} != {OCULUS_VISEMES}")
    _rows(f, oc["classes"])
    oculus = {
        r: (_profile(f, r, c["low"]), _profile(f, r, c["high"])) for r, c in oc["classes"].items()
    }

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

    f = DATA_FILES["arkit"]
    ar = _load(f)
    names = tuple(ar["blendshapes"])
    symmetric = set(ar["symmetric"])
    _rows(f, ar["classes"])
    arkit: dict[str, tuple[tuple[float, float], ...]] = {}
    for r, c in ar["classes"].items():
        entries: dict[str, tuple[float, float]] = {}
        for k, (base, gain) in c.items():
            targets = [k + "Left", k + "Right"] if k in symmetric else [k]
            if any(t not in names for t in targets):
                raise _bad(f, f"{r}: unknown blendshape {k!r}")
            for t in targets:
                entries[t] = (float(base), float(gain))
        arkit[r] = tuple(entries.get(n, (0.0, 0.0)) for n in names)

    f = DATA_FILES["live2d"]
    l2 = _load(f)
    _rows(f, l2["classes"])
    form = {r: float(v) for r, v in l2["classes"].items()}
    if any(not -1.0 <= v <= 1.0 for v in form.values()):
        raise _bad(f, f"mouth forms must be in [-1, 1], got {form}")

    close_jaw = (
        (names.index("mouthClose"), names.index("jawOpen"))
        if "mouthClose" in names and "jawOpen" in names
        else None
    )
    return Tables(
        oculus=oculus,
        rhubarb_by_key=by_key,
        rhubarb_wide=wide,
        wide_lip_height=float(rh["wide_lip_height"]),
        preston_blair=pb,
        arkit_names=names,
        arkit=arkit,
        arkit_close_jaw=close_jaw,
        live2d_open=str(l2["open_parameter"]),
        live2d_form=str(l2["form_parameter"]),
        form=form,
        oculus_low=np.array([oculus[r][0] for r in ROWS]),
        oculus_high=np.array([oculus[r][1] for r in ROWS]),
        arkit_base=np.array([[b for b, _ in arkit[r]] for r in ROWS]).reshape(len(ROWS), -1),
        arkit_gain=np.array([[g for _, g in arkit[r]] for r in ROWS]).reshape(len(ROWS), -1),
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
        (n, a, b) for n, a, b in zip(OCULUS_VISEMES, low, high, strict=True) if a != 0 or b != 0
    )
    keep = [i for i, (b, g) in enumerate(arkit) if b != 0 or g != 0 or i in (close_jaw or ())]
    ar = tuple((names[i], *arkit[i]) for i in keep)
    cj = None if close_jaw is None else (keep.index(close_jaw[0]), keep.index(close_jaw[1]))
    return Sparse(oculus=oc, arkit=ar, arkit_close_jaw=cj)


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


def openness(key: int, lip_height: float) -> float:
    """How open the mouth is, 0..1: the key image and the lip height blended (:data:`KEY_BLEND`)."""
    return KEY_BLEND * key / (len(KEYS) - 1) + (1.0 - KEY_BLEND) * lip_height


#: openness() of each key image without its lip-height term, and that term's factor: the
#: same doubles openness() computes (KEY_BLEND · key / 2 and 1 − KEY_BLEND), so
#: ``_KEY_OPEN[key] + _LIP_OPEN * h`` is openness(key, h) bit for bit.
_KEY_OPEN: Final[tuple[float, ...]] = tuple(KEY_BLEND * k / (len(KEYS) - 1) for k in KEYS)
_LIP_OPEN: Final = 1.0 - KEY_BLEND


# The unchecked forms (row and key from _check, h clipped), shared by frame_fields, which
# checks its arguments once for all the sets.  They compute the weights of a row's nonzero
# columns only (Tables.sparse) and start from dicts of 0.0 for the others; this gives
# what the whole vectors give, exactly: an all-zero column's weight is
# (1 − o) · 0 + o · 0 = 0.0 (o in [0, 1]), which rounds to 0.0, adds nothing to the sum of
# the weights and is never the largest (the weights sum to 1).
def _oculus(row: str, key: int, h: float) -> dict[str, float]:
    o = _KEY_OPEN[key] + _LIP_OPEN * h
    c = 1.0 - o
    t = tables()
    cols = t.sparse[row].oculus
    # Rounded to WEIGHT_DECIMALS, the rounding residue onto the (first) largest weight.
    r = [round(c * a + o * b, WEIGHT_DECIMALS) for _, a, b in cols]
    top = max(r)
    i = r.index(top)
    r[i] = round(top + (1.0 - sum(r)), WEIGHT_DECIMALS)
    out = t.oculus_zero.copy()
    for (name, _, _), w in zip(cols, r, strict=True):
        out[name] = w
    return out


def _rhubarb(row: str, key: int, h: float) -> str:
    t = tables()
    if key == KEYS[-1] and h >= t.wide_lip_height and row in t.rhubarb_wide:
        return t.rhubarb_wide[row]
    return t.rhubarb_by_key[row][key]


def _arkit(row: str, key: int, h: float) -> dict[str, float]:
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
    for (name, _, _), v in zip(sp.arkit, w, strict=True):
        out[name] = round(v, WEIGHT_DECIMALS)
    return out


def oculus_weights(viseme: str | None, key: int, lip_height: float) -> dict[str, float]:
    """The 15 Oculus/OpenXR viseme weights (all names, in OCULUS_VISEMES order; sum 1)."""
    row, key, h = _check(viseme, key, lip_height)
    return _oculus(row, key, h)


def rhubarb_shape(viseme: str | None, key: int, lip_height: float) -> str:
    """The Rhubarb / Preston Blair mouth shape letter, ``"A"`` .. ``"H"`` or ``"X"``."""
    row, key, h = _check(viseme, key, lip_height)
    return _rhubarb(row, key, h)


def arkit_weights(viseme: str | None, key: int, lip_height: float) -> dict[str, float]:
    """ARKit mouth blendshape weights 0..1, every name of the table, mouthClose ≤ jawOpen."""
    row, key, h = _check(viseme, key, lip_height)
    return _arkit(row, key, h)


def mouth_form(viseme: str | None, key: int = 0, lip_height: float = 0.0) -> float:
    """−1 (most rounded) … +1 (most spread), Live2D ``ParamMouthForm``; 0 unclassified."""
    row, _, _ = _check(viseme, key, lip_height)
    return tables().form[row]


#: :func:`frame_fields`' results by (viseme, key, lip height, outputs).  Frames repeat (a
#: pause is ``("silent", 0, 0.0)`` frame after frame, and the lip height has 4 decimals),
#: so many a frame's fields are a copy.  Shared by every session (the tables are), and
#: bounded: emptied when it holds MEMO_SIZE results (about 1.7 KB each with every output,
#: measured with tracemalloc: under 2 MB a process).
_memo: dict[tuple[str | None, int, float, frozenset[str]], dict[str, Any]] = {}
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
    viseme: str | None, key: int, lip_height: float, outputs: frozenset[str]
) -> dict[str, Any]:
    """The JSON fields to add to one frame for the requested ``outputs``.

    Args:
        viseme: the frame's class (one of :data:`VISEMES`) or ``None`` if unknown.
        key: the key image, 0 / 1 / 2.
        lip_height: 0..1 (clipped; must be finite).
        outputs: a subset of :data:`OUTPUTS`; ``key`` and ``lip_height`` add nothing
            (they are frame fields already).

    Returns:
        ``{"viseme": ..., "oculus": {...}, "rhubarb": "A", "arkit": {...},
        "mouth_form": f, "live2d": {...}}``, restricted to ``outputs``, in that order.
        The caller merges it into the frame dict.

    Raises:
        InvalidInput: an unknown output, viseme or key, or a non-finite lip height.
    """
    # Remembered for arguments of exactly these types only, so that an equal memo key
    # means equal arguments (True == 1 and 1 == 1.0; numpy scalars give numpy floats).
    memo_key = None
    if (
        type(key) is int
        and type(lip_height) is float
        and type(outputs) is frozenset
        and (viseme is None or type(viseme) is str)
    ):
        memo_key = (viseme, key, lip_height, outputs)
        known = _memo.get(memo_key)
        if known is not None:
            return _copied(known)
    if not outputs <= DEFAULT_OUTPUTS:
        raise InvalidInput(f"outputs {sorted(outputs - DEFAULT_OUTPUTS)} not in {OUTPUTS}")
    row, key, h = _check(viseme, key, lip_height)
    out: dict[str, Any] = {}
    if "viseme" in outputs:
        out["viseme"] = viseme
    if "oculus" in outputs:
        out["oculus"] = _oculus(row, key, h)
    if "rhubarb" in outputs:
        out["rhubarb"] = _rhubarb(row, key, h)
    if "arkit" in outputs:
        out["arkit"] = _arkit(row, key, h)
    if "mouth_form" in outputs:
        out["mouth_form"] = tables().form[row]
    if "live2d" in outputs:
        t = tables()
        out["live2d"] = {t.live2d_open: round(h, WEIGHT_DECIMALS), t.live2d_form: t.form[row]}
    if memo_key is None:
        return out
    if len(_memo) >= MEMO_SIZE:
        _memo.clear()
    _memo[memo_key] = out
    return _copied(out)


# ------------------------------------------------------------------ many frames at once
#: ``x · 10^WEIGHT_DECIMALS`` this close to a half is rounded by Python's round() (see
#: :func:`_round_many`); far above numpy's error in ``x · 10^4`` (a few ulps).
_HALF_MARGIN = 1e-6
_ROW_INDEX: Final[Mapping[str, int]] = {r: i for i, r in enumerate(ROWS)}


def _round_many(x: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """``round(v, WEIGHT_DECIMALS)`` for every element, exactly as Python rounds.

    numpy rounds ``rint(v · 10⁴) / 10⁴``; where ``v · 10⁴`` is not near a half, rint
    gives the integer Python's correctly rounded result is made of, and the division
    (correctly rounded) gives the same double.  Elements near a half, where the error of
    ``v · 10⁴`` could flip the rounding, are rounded by Python itself.
    """
    scaled = x * 10.0**WEIGHT_DECIMALS
    out: npt.NDArray[np.float64] = np.rint(scaled) / 10.0**WEIGHT_DECIMALS
    near = np.abs(scaled - np.floor(scaled) - 0.5) < _HALF_MARGIN
    if near.any():
        for idx in zip(*np.nonzero(near), strict=True):
            out[idx] = round(float(x[idx]), WEIGHT_DECIMALS)
    return out


def frame_fields_many(
    frames: Sequence[tuple[str | None, int, float]], outputs: frozenset[str]
) -> list[dict[str, Any]]:
    """:func:`frame_fields` for many ``(viseme, key, lip_height)`` at once: the same
    dicts (the same floats, bit for bit), with the Oculus and ARKit weights computed as
    arrays over all the frames (tested against :func:`frame_fields`)."""
    unknown = sorted(outputs - DEFAULT_OUTPUTS)
    if unknown:
        raise InvalidInput(f"outputs {unknown} not in {OUTPUTS}")
    checked = [_check(v, k, h) for v, k, h in frames]
    if not checked:
        return []
    t = tables()
    n = len(checked)
    rows = np.array([_ROW_INDEX[r] for r, _, _ in checked], dtype=np.int64)
    keys = np.array([k for _, k, _ in checked], dtype=np.float64)
    hs = np.array([h for _, _, h in checked], dtype=np.float64)
    # openness(): KEY_BLEND · key / 2 + (1 − KEY_BLEND) · h, in the same order of operations
    o = (KEY_BLEND * keys / (len(KEYS) - 1) + (1.0 - KEY_BLEND) * hs)[:, None]
    cols: list[list[Any]] = []
    names: list[str] = []
    if "viseme" in outputs:
        names.append("viseme")
        cols.append([v for v, _, _ in frames])
    if "oculus" in outputs:
        r = _round_many((1.0 - o) * t.oculus_low[rows] + o * t.oculus_high[rows])
        # _round_to_one: the residue of the (left-to-right) sum onto the first largest
        top = np.argmax(r, axis=1)
        at = np.arange(n)
        r[at, top] = _round_many(r[at, top] + (1.0 - np.cumsum(r, axis=1)[:, -1]))
        names.append("oculus")
        cols.append([dict(zip(OCULUS_VISEMES, w, strict=True)) for w in r.tolist()])
    if "rhubarb" in outputs:
        names.append("rhubarb")
        cols.append([_rhubarb(row, k, h) for row, k, h in checked])
    if "arkit" in outputs:
        w = t.arkit_base[rows] + t.arkit_gain[rows] * o
        w = np.where(w <= 0.0, 0.0, np.where(w > 1.0, 1.0, w))
        if t.arkit_close_jaw is not None:
            close, jaw = t.arkit_close_jaw
            w[:, close] = np.where(w[:, jaw] < w[:, close], w[:, jaw], w[:, close])
        names.append("arkit")
        cols.append([dict(zip(t.arkit_names, v, strict=True)) for v in _round_many(w).tolist()])
    if "mouth_form" in outputs:
        names.append("mouth_form")
        cols.append([t.form[row] for row, _, _ in checked])
    if "live2d" in outputs:
        names.append("live2d")
        cols.append(
            [
                {t.live2d_open: v, t.live2d_form: t.form[row]}
                for (row, _, _), v in zip(checked, _round_many(hs).tolist(), strict=True)
            ]
        )
    if not names:
        return [{} for _ in frames]
    return [dict(zip(names, vals, strict=True)) for vals in zip(*cols, strict=True)]
