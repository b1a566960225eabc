"""Streaming vs offline: how far ahead the causal filter must see.

    python -m bench.lookahead [--subset all|synthetic|natural] [--fps 24]

For each look-ahead L (frames) the streaming filter's key track is compared with the
offline filter's (the same filter with unbounded look-ahead) on every utterance:

* agreement: share of frames whose key image is the same;
* lag: the shift (frames, −4..+4) of the streaming track that maximises agreement
  with the offline one, in ms (positive = streaming later);
* latency: the session's computed algorithmic latency (``Session.latency_ms``);
* closure recall, silence closed and key/openness r of the streaming output
  (bench/metrics.py), so the cost of a short look-ahead shows in the figures users see.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from typing import Any

import numpy as np

from bench import metrics
from lipstream.core.analyze import analyze_samples
from lipstream.core.params import DEFAULT_FPS
from lipstream.core.session import Session, SessionConfig
from training.corpus import REPO_ROOT, load_corpus

LOOKAHEADS = (0, 1, 2, 3, 4, 6, 8)
SHIFTS = range(-4, 5)


def agreement(a: Sequence[int], b: Sequence[int]) -> float:
    x, y = np.asarray(a), np.asarray(b)
    return float(np.mean(x == y)) if x.size else float("nan")


def best_shift(stream: Sequence[int], offline: Sequence[int]) -> int:
    """Shift s maximising agreement of stream[t + s] with offline[t]."""
    x, y = np.asarray(stream), np.asarray(offline)
    n = min(x.size, y.size)
    best, best_s = -1.0, 0
    for s in SHIFTS:
        if s >= 0:
            a, b = x[s:n], y[: n - s]
        else:
            a, b = x[: n + s], y[-s:n]
        v = float(np.mean(a == b)) if a.size else -1.0
        if v > best + 1e-12 or (abs(v - best) <= 1e-12 and abs(s) < abs(best_s)):
            best, best_s = v, s
    return best_s


def run(subset: str, fps: int) -> dict[str, Any]:
    utts = load_corpus(subset)
    audio = [u.read() for u in utts]
    offline = [
        [
            f.key
            for f in analyze_samples(x, sr, fps=fps, filter="offline", outputs=frozenset()).frames
        ]
        for x, sr in audio
    ]
    rows = []
    for L in LOOKAHEADS:
        ms = 1000.0 * L / fps
        agree, shifts, scores = [], [], []
        for u, (x, sr), off in zip(utts, audio, offline, strict=True):
            res = analyze_samples(x, sr, fps=fps, lookahead_ms=ms, outputs=frozenset())
            keys = [f.key for f in res.frames]
            agree.append(agreement(keys, off))
            shifts.append(best_shift(keys, off))
            scores.append(metrics.score_utterance(res.to_json()["frames"], u, fps))
        lat = Session(SessionConfig(sample_rate=16000, fps=fps, lookahead_ms=ms)).latency_ms
        s = metrics.aggregate(scores).summary()
        rows.append(
            {
                "L": L,
                "lookahead_ms": round(ms, 1),
                "latency_ms": round(lat or 0.0, 1),
                "agreement": float(np.mean(agree)),
                "lag_ms": 1000.0 * float(np.median(shifts)) / fps,
                "mean_shift_frames": float(np.mean(shifts)),
                "closure_recall": s["closure_recall"],
                "silence_closed": s["silence_closed"],
                "r_key": s["r_key"],
                "r_lip": s["r_lip"],
            }
        )
    return {"subset": subset, "fps": fps, "utterances": len(utts), "rows": rows}


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--subset", default="all", choices=["all", "synthetic", "natural"])
    ap.add_argument("--fps", type=int, default=DEFAULT_FPS)
    ap.add_argument("--out", default=str(REPO_ROOT / "bench" / "out" / "lookahead.json"))
    args = ap.parse_args(argv)
    res = run(args.subset, args.fps)
    print(f"{res['utterances']} utterances, {args.subset}, {args.fps} fps")
    print("  L  look-ahead  latency  agree   lag  close%  sil%  r_key  r_lip")

    def num(v: float | None, scale: float = 1.0, fmt: str = "6.3f") -> str:
        return "     -" if v is None else format(scale * v, fmt)

    for r in res["rows"]:
        print(
            f"{r['L']:3d} {r['lookahead_ms']:8.1f}ms {r['latency_ms']:6.1f}ms "
            f"{100 * r['agreement']:5.1f}% {r['lag_ms']:+5.0f}ms "
            f"{num(r['closure_recall'], 100, '6.1f')} {num(r['silence_closed'], 100, '5.1f')} "
            f"{num(r['r_key'])} {num(r['r_lip'])}"
        )
    with open(args.out, "w", encoding="utf-8") as fh:
        json.dump(res, fh, indent=1)


if __name__ == "__main__":
    main()
