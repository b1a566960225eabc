"""§3.2 of the paper as printed, offline over a whole utterance: the baseline.

    ELT ─► cut points ─► peak-wise thresholds (Eq. 3, 4) ─► key frames (local maxima
        + Poisson-disk sampling) ─► quantisation (Eq. 5) ─► 2-frame dilation ─►
        erosion of blanks ─► emphasis of long holds (Table 2)

Nothing here is tuned: every constant is the paper's (``params``), frame-counted
ones scaled from 24 fps.  Ambiguities of the text and how they are read here:

* cut points are frames ``i`` with ELT[i+1] − ELT[i] > 0 and ELT[i] − ELT[i−1] ≤ 0;
  frame 0 is a cut point; segment n is ``[cut_n, cut_{n+1})`` (Eq. 5's range) and
  its max/min are taken over that range;
* local maxima: ELT[i] > ELT[i−1] and ELT[i] ≥ ELT[i+1] (plateaus count once);
* Poisson-disk sampling: dart throwing over a seeded random permutation of the
  frames; a frame is taken if no key frame is closer than the disk (5 frames);
  the maxima are taken first and unconditionally;
* dilation: ``d[i] = max(v[i], v[i+1])`` with blanks = −1 (the text's window of 2);
* erosion: a blank run takes its head value V1 in its first half and its tail value
  V2 in its second half; between 0 and 2 the centre frame (odd run) or the two
  centre frames (even run) become 1; leading/trailing blank runs take the one
  neighbour they have;
* Table 2 "inserting" replaces frames (the length of the animation is kept).
"""

from __future__ import annotations

import itertools

import numpy as np
import numpy.typing as npt

from lipstream.core.params import (
    DILATION_FRAMES,
    DISK_FRAMES,
    EMPH_INSERT,
    EMPH_LONG,
    EMPH_MID,
    POISSON_SEED,
    scale_frames,
)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BLANK = -1


def cut_points(elt: FloatArray) -> list[int]:
    """Frame 0 and every frame where a fall (or flat) turns into a rise."""
    n = elt.size
    cuts = [0]
    for i in range(1, n - 1):
        if elt[i + 1] - elt[i] > 0 and elt[i] - elt[i - 1] <= 0:
            cuts.append(i)
    return cuts


def segment_thresholds(elt: FloatArray, tau1: float, tau2: float) -> tuple[FloatArray, FloatArray]:
    """Per-frame threshold1 (Eq. 3) and threshold2 (Eq. 4) of its segment."""
    n = elt.size
    t1 = np.zeros(n)
    t2 = np.zeros(n)
    cuts = [*cut_points(elt), n]
    for a, b in itertools.pairwise(cuts):
        if b <= a:
            continue
        lo = float(elt[a:b].min())
        hi = float(elt[a:b].max())
        t1[a:b] = lo + tau1  # Eq. 3
        t2[a:b] = (hi - lo) / 2 + lo + tau2  # Eq. 4
    return t1, t2


def quantise(elt: FloatArray, t1: FloatArray, t2: FloatArray) -> IntArray:
    """Eq. 5: 0 if ELT ≤ threshold1, 1 if ≤ threshold2, else 2."""
    return np.where(elt <= t1, 0, np.where(elt <= t2, 1, 2)).astype(np.int64)


def constant_quantise(elt: FloatArray) -> IntArray:
    """Eq. 2: constant thresholds 1/3 and 2/3 on every frame (the paper's foil)."""
    return np.where(elt < 1 / 3, 0, np.where(elt < 2 / 3, 1, 2)).astype(np.int64)


def local_maxima(elt: FloatArray) -> list[int]:
    n = elt.size
    return [i for i in range(1, n - 1) if elt[i] > elt[i - 1] and elt[i] >= elt[i + 1]]


def poisson_keys(n: int, initial: list[int], disk: int, seed: int = POISSON_SEED) -> list[int]:
    """Initial key frames plus dart-throwing samples at least ``disk`` apart."""
    taken = np.zeros(n, dtype=bool)
    taken[initial] = True
    near = np.zeros(n, dtype=np.int64)  # number of keys within the disk
    for k in initial:
        near[max(0, k - disk + 1) : k + disk] += 1
    rng = np.random.default_rng(seed)
    for c in rng.permutation(n):
        if near[c] == 0:
            taken[c] = True
            near[max(0, c - disk + 1) : c + disk] += 1
    return [int(i) for i in np.flatnonzero(taken)]


def dilate(v: IntArray, width: int = DILATION_FRAMES) -> IntArray:
    """``d[i] = max(v[i .. i + width − 1])``; blanks are −1."""
    n = v.size
    out = v.copy()
    for w in range(1, width):
        out[: n - w] = np.maximum(out[: n - w], v[w:])
    return out


def erode_blanks(v: IntArray) -> IntArray:
    """Fill blank runs from their head value V1 and tail value V2 (Fig. 6)."""
    out = v.copy()
    n = v.size
    i = 0
    while i < n:
        if out[i] != BLANK:
            i += 1
            continue
        j = i
        while j < n and out[j] == BLANK:
            j += 1
        v1 = int(out[i - 1]) if i > 0 else None
        v2 = int(out[j]) if j < n else None
        fill_run(out, i, j, v1, v2)
        i = j
    return out


def fill_run(out: IntArray, a: int, b: int, v1: int | None, v2: int | None) -> None:
    """Fill ``out[a:b]`` between head ``v1`` and tail ``v2`` (either may be None)."""
    if v1 is None and v2 is None:
        out[a:b] = 0
        return
    if v1 is None or v2 is None:
        only = v2 if v1 is None else v1
        assert only is not None
        out[a:b] = only
        return
    length = b - a
    half = length // 2
    out[a : a + half] = v1
    out[a + half : b] = v2
    if {v1, v2} == {0, 2}:
        if length % 2:
            out[a + half] = 1
        elif length >= 2:
            out[a + half - 1 : a + half + 1] = 1


def emphasise(v: IntArray, fps: int) -> IntArray:
    """Table 2: break long holds so the mouth keeps moving (Fig. 7)."""
    long_, mid, ins = (scale_frames(k, fps) for k in (EMPH_LONG, EMPH_MID, EMPH_INSERT))
    out = v.copy()
    n = v.size
    i = 0
    while i < n:
        j = i
        while j < n and v[j] == v[i]:
            j += 1
        length = j - i
        val = int(v[i])
        post = int(v[j]) if j < n else None
        centre = i + length // 2
        three = slice(max(i, centre - ins // 2), min(j, centre - ins // 2 + ins))
        if val == 2:
            if length >= long_:
                out[three] = 1  # Fig. 7(a)
            elif length >= mid:
                out[centre] = 1  # Fig. 7(b)
        elif val == 1:
            if length >= long_ and post == 0:
                out[three] = 2  # Fig. 7(c)
            elif length >= long_ and post == 2:
                out[three] = 0  # Fig. 7(d)
            elif mid <= length < long_:
                out[centre] = 0  # Fig. 7(e)
        i = j
    return out


def reference_filter(
    elt: FloatArray, fps: int, tau1: float, tau2: float, keys_only: bool = True
) -> IntArray:
    """The whole of §3.2 on an ELT (0..1) → key images 0/1/2, one per frame.

    With ``keys_only=False`` the thresholds of Eq. 5 are applied on every frame and
    nothing else is done: the "Eq. 5 on every frame" reading of §3.2, kept to measure
    what the key-frame sampling costs at closures (docs/METHOD.md).
    """
    n = elt.size
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    t1, t2 = segment_thresholds(elt, tau1, tau2)
    q = quantise(elt, t1, t2)
    if not keys_only:
        return q
    keys = poisson_keys(n, local_maxima(elt), scale_frames(DISK_FRAMES, fps))
    v = np.full(n, BLANK, dtype=np.int64)
    v[keys] = q[keys]
    v = dilate(v)
    v = erode_blanks(v)
    return emphasise(v, fps)
