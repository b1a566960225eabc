"""Mouth-form truth: how wide or rounded the lips should be at each frame.

The width dimension of the mouth, −1 rounded … +1 spread (the ``mouth_form`` field), has a
truth built from each utterance's phone alignment (docs/METHOD.md, "Mouth form"); the
viseme model's form head is trained on it (:mod:`training.visemes`) and the benchmarks
score against it (``bench/form.py``):

1. every vowel and every consonant with a lip shape of its own (w, ʃ ʒ tʃ dʒ, the
   retroflex sibilants, ɹ, f/v) takes its value from the per-phone table
   (``training/data/phones.json`` "form"; a diphthong moves linearly from its first value
   to its second); silence is 0;
2. every other consonant (t d n s z k g l h j …, and p b m, whose lips are free to take
   the shape of the next vowel) takes the form of the vowels around it within the same
   stretch of speech: linear in time between the end of the vowel before and the start
   of the vowel after, at the consonant's midpoint; one vowel in reach → its value; none → 0;
3. the 1 ms step curve is smoothed with a centred 60 ms moving average and sampled at
   each frame's time.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from functools import cache

import numpy as np
import numpy.typing as npt

from training.corpus import Phone
from training.phones import TABLE_PATH

FloatArray = npt.NDArray[np.float64]

GRID_S = 0.001
SMOOTH_S = 0.060


@cache
def form_table() -> dict[str, tuple[float, float]]:
    """Canonical phone → (form at its start, form at its end); coarticulated phones absent."""
    with TABLE_PATH.open(encoding="utf-8") as fh:
        raw = json.load(fh)["form"]
    out: dict[str, tuple[float, float]] = {}
    for k, v in raw.items():
        if k.startswith("_"):
            continue
        a, b = (v, v) if isinstance(v, int | float) else v
        out[k] = (float(a), float(b))
    return out


def _vowel_near(
    phones: Sequence[Phone],
    own: Sequence[tuple[float, float] | str | None],
    order: range,
    *,
    last: bool,
) -> tuple[float, float] | None:
    """The first vowel met walking ``order`` within the same stretch of speech (silence or
    noise ends it): (its end and end form, ``last``) or (its start and start form)."""
    for j in order:
        q, v = phones[j], own[j]
        if q.cls.is_silence or q.cls.is_noise:
            return None
        if q.cls.is_vowel and isinstance(v, tuple):
            return (q.end, v[1]) if last else (q.start, v[0])
    return None


def _phone_values(phones: Sequence[Phone]) -> list[tuple[float, float] | None]:
    """(start, end) form of every phone; None for noise (no truth)."""
    table = form_table()
    own: list[tuple[float, float] | str | None] = []
    for p in phones:
        if p.cls.is_noise:
            own.append(None)
        elif p.cls.is_silence:
            own.append((0.0, 0.0))
        elif p.cls.canonical in table:
            own.append(table[p.cls.canonical])
        else:
            own.append("coart")
    out: list[tuple[float, float] | None] = []
    for i, v in enumerate(own):
        if not isinstance(v, str):
            out.append(v)
            continue
        p = phones[i]
        mid = 0.5 * (p.start + p.end)
        before = _vowel_near(phones, own, range(i - 1, -1, -1), last=True)
        after = _vowel_near(phones, own, range(i + 1, len(phones)), last=False)
        if before and after:
            (t0, v0), (t1, v1) = before, after
            w = 0.0 if t1 <= t0 else min(1.0, max(0.0, (mid - t0) / (t1 - t0)))
            val = v0 + w * (v1 - v0)
        elif before or after:
            val = (before or after)[1]  # type: ignore[index]
        else:
            val = 0.0
        out.append((val, val))
    return out


def truth_curve(phones: Sequence[Phone]) -> tuple[FloatArray, FloatArray]:
    """The form truth on a 1 ms grid, smoothed (60 ms centred mean): (times, values; NaN
    inside noise phones and outside the alignment)."""
    end = phones[-1].end if phones else 0.0
    grid = np.arange(0.0, end + GRID_S, GRID_S)
    raw = np.zeros(len(grid))
    valid = np.ones(len(grid), dtype=bool)
    for p, v in zip(phones, _phone_values(phones), strict=True):
        a = round(p.start / GRID_S)
        b = max(a, round(p.end / GRID_S))
        if v is None:
            valid[a:b] = False
        elif v[0] == v[1] or b - a < 2:
            raw[a:b] = v[0]
        else:
            raw[a:b] = np.linspace(v[0], v[1], b - a)
    half = round(SMOOTH_S / GRID_S / 2)
    kernel = np.ones(2 * half + 1)
    num = np.convolve(np.where(valid, raw, 0.0), kernel, mode="same")
    den = np.convolve(valid.astype(np.float64), kernel, mode="same")
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(valid & (den > 0), num / den, np.nan)
    return grid, out


def frame_truth(phones: Sequence[Phone], n: int, fps: float) -> FloatArray:
    """The form truth at frames ``0 .. n-1`` (time i / fps); NaN outside speech phones."""
    grid, curve = truth_curve(phones)
    t = np.arange(n) / fps
    i = np.rint(t / GRID_S).astype(np.int64)
    out = np.full(n, np.nan)
    ok = (i >= 0) & (i < len(grid))
    out[ok] = curve[i[ok]]
    starts = np.array([p.start for p in phones])
    ends = np.array([p.end for p in phones])
    idx = np.searchsorted(starts, t, side="right") - 1
    inside = (idx >= 0) & (t < ends[np.clip(idx, 0, None)])
    speech = np.array(
        [
            bool(ok_) and not (phones[j].cls.is_silence or phones[j].cls.is_noise)
            for ok_, j in zip(inside, idx, strict=True)
        ]
    )
    out[~speech] = np.nan
    return out


__all__ = ["GRID_S", "SMOOTH_S", "form_table", "frame_truth", "truth_curve"]
