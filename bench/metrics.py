"""Accuracy metrics: a frame track scored against an utterance's phone timing. Pure functions.

Frames are `lipstream analyze` JSON frames: {"frame": i, "time": t_s, "key": 0|1|2,
"lip_height": float, optional "viseme": str}; a frame is a point sample at `time` (= i/fps).

Definitions (all times in seconds; T = 1/fps):

- closure recall: consecutive bilabial phones (p b m, resolved Julius q/N before them) are
  merged into one closure event [s, e). Events shorter than T are widened to T around their
  midpoint. An event is recalled if some frame with s <= time < e has key 0.
  Score = recalled / events (micro over utterances).
- silence closed: consecutive silence phones are merged into pauses; pauses >= 300 ms count,
  trimmed by 50 ms at both ends (opening/closing around speech is allowed there). Score =
  frames with key 0 / frames inside the trimmed pauses.
- openness r: truth = per-phone openness (phones.json) as a step curve on a 1 ms grid,
  smoothed by a Gaussian of sigma 15 ms (FWHM 35 ms) with normalised convolution so noise
  phones (spn, NaN) do not leak; frames inside noise are excluded. Pearson r of key and,
  separately, lip_height against the curve at frame times, over all frames of the utterance.
  Aggregate = mean of per-utterance r.
- open-vowel reach: open-vowel phones (openness >= 0.8) lasting >= 60 ms; reached if some frame
  inside [start, end) has key 2. Micro share.
- changes/s: key changes between consecutive frames whose later frame lies in speech (inside a
  non-silence phone), divided by speech time (speech frames x T).
- motionless share: a hold is a maximal run of equal keys lasting >= 0.5 s; share of speech
  frames that lie in holds.
- lag: for shifts d in -200..+200 ms (10 ms steps) r(d) = corr(out(t), truth(t - d)); lag is the
  d maximising r; positive = the output is late. Aggregate: argmax of the mean r(d) curve.
- key truth: what the three drawings should show at a frame: 0 (closed) inside bilabials (p b m)
  and silence, 2 (open) inside open vowels (openness >= 0.8), 1 (partly open) in every other
  phone. Over speech frames (frames inside a non-silence, non-noise phone): `open_shown_closed` =
  share of truth-1-or-2 frames shown key 0; `open_vowel_closed` = share of open-vowel frames
  shown key 0; `partly_share` = share of speech frames shown key 1; `r_key_speech` = Pearson r of
  key against the openness curve over speech frames only (mean of per-utterance r).
- viseme accuracy: frames with a "viseme" field vs the viseme of the phone at that time
  (silence -> "silent"; noise frames excluded); confusion[truth][predicted] counts.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from training.corpus import Phone, Utterance, phone_index
from training.phones import VISEMES

PAUSE_MIN_S = 0.300
PAUSE_TRIM_S = 0.050
OPEN_VOWEL_MIN_S = 0.060
HOLD_MIN_S = 0.5
TRUTH_SMOOTH_SIGMA_S = 0.015
GRID_S = 0.001
LAG_SHIFTS_MS: tuple[int, ...] = tuple(range(-200, 201, 10))

Frame = Mapping[str, Any]
FloatArray = npt.NDArray[np.float64]


def merge_runs(phones: Sequence[Phone], pred: str) -> list[tuple[float, float]]:
    """Merge consecutive phones for which `getattr(cls, pred)` holds into (start, end) spans."""
    spans: list[tuple[float, float]] = []
    for p in phones:
        if getattr(p.cls, pred):
            if spans and abs(spans[-1][1] - p.start) < 1e-6:
                spans[-1] = (spans[-1][0], p.end)
            else:
                spans.append((p.start, p.end))
    return spans


def _arrays(frames: Sequence[Frame]) -> tuple[FloatArray, FloatArray, FloatArray]:
    t = np.array([float(f["time"]) for f in frames], dtype=np.float64)
    key = np.array([float(f["key"]) for f in frames], dtype=np.float64)
    lip = np.array([float(f.get("lip_height", np.nan)) for f in frames], dtype=np.float64)
    return t, key, lip


def _in_span(t: FloatArray, a: float, b: float) -> npt.NDArray[np.bool_]:
    return (t >= a - 1e-9) & (t < b - 1e-9)


def truth_curve(phones: Sequence[Phone]) -> tuple[FloatArray, FloatArray]:
    """Smoothed openness on a 1 ms grid: (grid times, values; NaN inside noise phones)."""
    end = phones[-1].end if phones else 0.0
    grid = np.arange(0.0, end + GRID_S, GRID_S)
    idx = phone_index(phones, grid)
    raw = np.array([phones[i].cls.openness if i >= 0 else 0.0 for i in idx])
    valid = np.isfinite(raw)
    sigma = TRUTH_SMOOTH_SIGMA_S / GRID_S
    half = math.ceil(4 * sigma)
    x = np.arange(-half, half + 1)
    kernel = np.exp(-0.5 * (x / sigma) ** 2)
    num = np.convolve(np.where(valid, raw, 0.0), kernel, mode="same")
    den = np.convolve(valid.astype(np.float64), kernel, mode="same")
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(valid & (den > 0), num / den, np.nan)
    return grid, out


def _sample(grid: FloatArray, curve: FloatArray, t: FloatArray) -> FloatArray:
    i = np.rint(t / GRID_S).astype(np.int64)
    ok = (i >= 0) & (i < len(grid))
    out = np.full(t.shape, np.nan)
    out[ok] = curve[i[ok]]
    return out


def pearson(a: FloatArray, b: FloatArray) -> float:
    m = np.isfinite(a) & np.isfinite(b)
    if m.sum() < 3:
        return math.nan
    x, y = a[m] - a[m].mean(), b[m] - b[m].mean()
    den = math.sqrt(float((x * x).sum() * (y * y).sum()))
    return float((x * y).sum() / den) if den > 0 else math.nan


@dataclass
class Score:
    """Counts and per-utterance statistics; `aggregate` sums counts, averages r."""

    n_utts: int = 0
    closure_hits: int = 0
    closure_events: int = 0
    silence_closed: int = 0
    silence_frames: int = 0
    open_hits: int = 0
    open_events: int = 0
    changes: int = 0
    speech_frames: int = 0
    motionless_frames: int = 0
    fps: float = 24.0
    r_key: list[float] = field(default_factory=list)
    r_lip: list[float] = field(default_factory=list)
    lag_curves_lip: list[list[float]] = field(default_factory=list)
    lag_curves_key: list[list[float]] = field(default_factory=list)
    viseme_confusion: dict[str, dict[str, int]] = field(default_factory=dict)
    open_frames: int = 0  # speech frames whose truth is partly open or open
    open_closed: int = 0  # ... of them shown key 0
    ov_frames: int = 0  # open-vowel frames
    ov_closed: int = 0  # ... of them shown key 0
    partly_frames: int = 0  # speech frames shown key 1
    key_speech_frames: int = 0  # speech frames (denominator of partly_share)
    r_key_speech: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, float | int | None]:
        def share(a: int, b: int) -> float | None:
            return a / b if b else None

        def mean(xs: list[float]) -> float | None:
            v = [x for x in xs if math.isfinite(x)]
            return float(np.mean(v)) if v else None

        def lag(curves: list[list[float]]) -> float | None:
            arr = np.array(curves, dtype=np.float64)
            if arr.size == 0 or not np.isfinite(arr).any():
                return None
            with np.errstate(invalid="ignore"):
                m = np.nanmean(arr, axis=0)
            return float(LAG_SHIFTS_MS[int(np.nanargmax(m))])

        vis_total = sum(sum(r.values()) for r in self.viseme_confusion.values())
        vis_ok = sum(r.get(k, 0) for k, r in self.viseme_confusion.items())
        speech_s = self.speech_frames / self.fps
        return {
            "utterances": self.n_utts,
            "closure_recall": share(self.closure_hits, self.closure_events),
            "closure_events": self.closure_events,
            "silence_closed": share(self.silence_closed, self.silence_frames),
            "r_key": mean(self.r_key),
            "r_lip": mean(self.r_lip),
            "open_vowel_reach": share(self.open_hits, self.open_events),
            "changes_per_s": self.changes / speech_s if speech_s else None,
            "motionless_share": share(self.motionless_frames, self.speech_frames),
            "lag_ms_lip": lag(self.lag_curves_lip),
            "lag_ms_key": lag(self.lag_curves_key),
            "viseme_accuracy": share(vis_ok, vis_total),
            "open_shown_closed": share(self.open_closed, self.open_frames),
            "open_vowel_closed": share(self.ov_closed, self.ov_frames),
            "partly_share": share(self.partly_frames, self.key_speech_frames),
            "r_key_speech": mean(self.r_key_speech),
        }


def closure_recall(frames: Sequence[Frame], phones: Sequence[Phone], fps: float) -> tuple[int, int]:
    """(recalled closure events, closure events)."""
    t, key, _ = _arrays(frames)
    period = 1.0 / fps
    hits = 0
    events = merge_runs(phones, "is_bilabial")
    for a, b in events:
        if b - a < period:
            mid = 0.5 * (a + b)
            a, b = mid - period / 2, mid + period / 2
        hits += bool(np.any(_in_span(t, a, b) & (key == 0)))
    return hits, len(events)


def closure_recall_by_phone(
    frames: Sequence[Frame], phones: Sequence[Phone], fps: float
) -> dict[str, tuple[int, int]]:
    """:func:`closure_recall` per bilabial phone: ``{"p": (hits, events), "b": ..., "m": ...}``;
    a merged event counts for its first bilabial phone."""
    t, key, _ = _arrays(frames)
    period = 1.0 / fps
    out: dict[str, tuple[int, int]] = {}
    for a, b in merge_runs(phones, "is_bilabial"):
        first = next(p for p in phones if p.cls.is_bilabial and p.end > a and p.start < b)
        if b - a < period:
            mid = 0.5 * (a + b)
            a, b = mid - period / 2, mid + period / 2
        hit = bool(np.any(_in_span(t, a, b) & (key == 0)))
        h, n = out.get(first.cls.canonical, (0, 0))
        out[first.cls.canonical] = (h + hit, n + 1)
    return out


def silence_closed(frames: Sequence[Frame], phones: Sequence[Phone]) -> tuple[int, int]:
    """(key-0 frames, frames) inside pauses >= 300 ms, trimmed by 50 ms each side."""
    t, key, _ = _arrays(frames)
    closed = total = 0
    for a, b in merge_runs(phones, "is_silence"):
        if b - a >= PAUSE_MIN_S:
            m = _in_span(t, a + PAUSE_TRIM_S, b - PAUSE_TRIM_S)
            total += int(m.sum())
            closed += int((m & (key == 0)).sum())
    return closed, total


def open_vowel_reach(frames: Sequence[Frame], phones: Sequence[Phone]) -> tuple[int, int]:
    t, key, _ = _arrays(frames)
    hits = events = 0
    for p in phones:
        if p.cls.is_open_vowel and p.end - p.start >= OPEN_VOWEL_MIN_S:
            events += 1
            hits += bool(np.any(_in_span(t, p.start, p.end) & (key == 2)))
    return hits, events


def speech_mask(frames: Sequence[Frame], phones: Sequence[Phone]) -> npt.NDArray[np.bool_]:
    t, _, _ = _arrays(frames)
    idx = phone_index(phones, t)
    return np.array([i >= 0 and not phones[i].cls.is_silence for i in idx], dtype=bool)


def motion(frames: Sequence[Frame], phones: Sequence[Phone], fps: float) -> tuple[int, int, int]:
    """(key changes landing in speech frames, speech frames, speech frames inside holds)."""
    _, key, _ = _arrays(frames)
    speech = speech_mask(frames, phones)
    changed = np.zeros(len(key), dtype=bool)
    changed[1:] = key[1:] != key[:-1]
    in_hold = np.zeros(len(key), dtype=bool)
    min_len = math.ceil(HOLD_MIN_S * fps - 1e-9)
    start = 0
    for i in range(1, len(key) + 1):
        if i == len(key) or key[i] != key[start]:
            if i - start >= min_len:
                in_hold[start:i] = True
            start = i
    return int((changed & speech).sum()), int(speech.sum()), int((in_hold & speech).sum())


def openness_correlation(
    frames: Sequence[Frame], phones: Sequence[Phone]
) -> tuple[float, float, list[float], list[float]]:
    """(r_key, r_lip, r(d) for lip over LAG_SHIFTS_MS, r(d) for key)."""
    t, key, lip = _arrays(frames)
    grid, curve = truth_curve(phones)
    truth = _sample(grid, curve, t)
    curves_lip, curves_key = [], []
    for d in LAG_SHIFTS_MS:
        shifted = _sample(grid, curve, t - d / 1000.0)
        curves_lip.append(pearson(lip, shifted))
        curves_key.append(pearson(key, shifted))
    return pearson(key, truth), pearson(lip, truth), curves_lip, curves_key


def best_lag_ms(curve: Sequence[float]) -> float | None:
    arr = np.array(curve, dtype=np.float64)
    if not np.isfinite(arr).any():
        return None
    return float(LAG_SHIFTS_MS[int(np.nanargmax(arr))])


def key_truth(
    frames: Sequence[Frame], phones: Sequence[Phone]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """(truth key per frame, speech mask, open-vowel mask); see the module docstring."""
    t, _, _ = _arrays(frames)
    idx = phone_index(phones, t)
    truth = np.zeros(len(t), dtype=np.int64)
    speech = np.zeros(len(t), dtype=bool)
    ov = np.zeros(len(t), dtype=bool)
    for n, i in enumerate(idx):
        if i < 0:
            continue
        c = phones[i].cls
        if c.is_silence or not math.isfinite(c.openness):
            continue
        speech[n] = True
        if c.is_bilabial:
            truth[n] = 0
        elif c.is_open_vowel:
            truth[n], ov[n] = 2, True
        else:
            truth[n] = 1
    return truth, speech, ov


def key_meaning(
    frames: Sequence[Frame], phones: Sequence[Phone]
) -> tuple[int, int, int, int, int, int, float]:
    """(open frames, of them closed, open-vowel frames, of them closed, key-1 speech frames,
    speech frames, r of key vs openness over speech frames)."""
    t, key, _ = _arrays(frames)
    truth, speech, ov = key_truth(frames, phones)
    want_open = speech & (truth > 0)
    grid, curve = truth_curve(phones)
    r = pearson(np.where(speech, key, np.nan), _sample(grid, curve, t))
    return (
        int(want_open.sum()),
        int((want_open & (key == 0)).sum()),
        int(ov.sum()),
        int((ov & (key == 0)).sum()),
        int((speech & (key == 1)).sum()),
        int(speech.sum()),
        r,
    )


def viseme_confusion(frames: Sequence[Frame], phones: Sequence[Phone]) -> dict[str, dict[str, int]]:
    conf: dict[str, dict[str, int]] = {}
    t, _, _ = _arrays(frames)
    idx = phone_index(phones, t)
    for f, i in zip(frames, idx, strict=True):
        pred = f.get("viseme")
        if pred is None:
            continue
        truth = "silent" if i < 0 else phones[i].cls.viseme
        if truth is None:
            continue
        row = conf.setdefault(truth, {})
        row[str(pred)] = row.get(str(pred), 0) + 1
    return conf


def score_utterance(frames: Sequence[Frame], utt: Utterance, fps: float) -> Score:
    """All metrics for one utterance (frames past the last phone are ignored)."""
    end = utt.duration
    frames = [f for f in frames if float(f["time"]) < end]
    phones = utt.phones
    s = Score(n_utts=1, fps=fps)
    s.closure_hits, s.closure_events = closure_recall(frames, phones, fps)
    s.silence_closed, s.silence_frames = silence_closed(frames, phones)
    s.open_hits, s.open_events = open_vowel_reach(frames, phones)
    s.changes, s.speech_frames, s.motionless_frames = motion(frames, phones, fps)
    r_key, r_lip, lag_lip, lag_key = openness_correlation(frames, phones)
    s.r_key, s.r_lip = [r_key], [r_lip]
    s.lag_curves_lip, s.lag_curves_key = [lag_lip], [lag_key]
    s.viseme_confusion = viseme_confusion(frames, phones)
    (
        s.open_frames,
        s.open_closed,
        s.ov_frames,
        s.ov_closed,
        s.partly_frames,
        s.key_speech_frames,
        r_sp,
    ) = key_meaning(frames, phones)
    s.r_key_speech = [r_sp]
    return s


def aggregate(scores: Sequence[Score]) -> Score:
    out = Score(fps=scores[0].fps if scores else 24.0)
    for s in scores:
        out.n_utts += s.n_utts
        out.closure_hits += s.closure_hits
        out.closure_events += s.closure_events
        out.silence_closed += s.silence_closed
        out.silence_frames += s.silence_frames
        out.open_hits += s.open_hits
        out.open_events += s.open_events
        out.changes += s.changes
        out.speech_frames += s.speech_frames
        out.motionless_frames += s.motionless_frames
        out.r_key += s.r_key
        out.r_key_speech += s.r_key_speech
        out.open_frames += s.open_frames
        out.open_closed += s.open_closed
        out.ov_frames += s.ov_frames
        out.ov_closed += s.ov_closed
        out.partly_frames += s.partly_frames
        out.key_speech_frames += s.key_speech_frames
        out.r_lip += s.r_lip
        out.lag_curves_lip += s.lag_curves_lip
        out.lag_curves_key += s.lag_curves_key
        for k, row in s.viseme_confusion.items():
            dst = out.viseme_confusion.setdefault(k, {})
            for p, n in row.items():
                dst[p] = dst.get(p, 0) + n
    return out


def confusion_table(conf: Mapping[str, Mapping[str, int]]) -> list[list[int]]:
    """Dense matrix rows=truth, cols=predicted, in VISEMES order."""
    return [[int(conf.get(a, {}).get(b, 0)) for b in VISEMES] for a in VISEMES]
