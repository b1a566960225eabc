"""Each departure of lipstream's filter from the paper, switched off one at a time.

    python -m bench.ablation [--subset all|synthetic|natural]

Runs the streaming filter (default look-ahead) over the corpus with lipstream's
defaults, then with one departure reverted to the paper's reading, and prints the
accuracy figures of bench/metrics.py for natural and synthetic speech.  The
departures are named D1..D10 in ``lipstream.core.params`` / ``streaming``; D5–D7 and D9
belong to the per-peak filter (``keys="peaks"``), so they are switched off from that one.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

from bench import metrics
from lipstream.core.analyze import analyze_samples
from training.corpus import load_corpus

#: (label, settings that revert one departure)
VARIANTS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("lipstream defaults", {}),
    ("D2 off: fixed power threshold 1e4", {"power": "fixed"}),
    ("D3 off: 9-frame smoothing", {"smoothing": 9}),
    ("D4 off: no closure detector", {"closure_detect": False}),
    ("D11 off: no lip closures heard", {"labial_closure": False}),
    ("D10 off: per-peak key images (keys=peaks)", {"keys": "peaks"}),
    ("peaks, D5 off: valleys not key frames", {"keys": "peaks", "valley_keys": False}),
    ("peaks, D6 off: no emphasis of holds", {"keys": "peaks", "causal_emphasis": False}),
    ("peaks, D7 on: level quantiser", {"keys": "peaks", "quantiser": "level"}),
    ("peaks, D9 off: unbounded dilation/erosion", {"keys": "peaks", "horizon": 0}),
)
COLS = (
    "closure_recall",
    "silence_closed",
    "r_key",
    "r_lip",
    "open_vowel_reach",
    "changes_per_s",
    "motionless_share",
    "open_shown_closed",
    "open_vowel_closed",
    "r_key_speech",
)


def run(subset: str) -> list[tuple[str, str, dict[str, Any]]]:
    utts = load_corpus(subset)
    audio = [u.read() for u in utts]
    rows = []
    for label, tune in VARIANTS:
        by_src: dict[str, list[metrics.Score]] = {}
        for u, (x, sr) in zip(utts, audio, strict=True):
            res = analyze_samples(x, sr, outputs=frozenset(), **tune)
            by_src.setdefault(u.source, []).append(
                metrics.score_utterance(res.to_json()["frames"], u, res.params.fps)
            )
        for src, scores in sorted(by_src.items()):
            rows.append((label, src, metrics.aggregate(scores).summary()))
    return rows


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--subset", default="all", choices=["all", "synthetic", "natural"])
    args = ap.parse_args(argv)
    print(
        "| variant | source | close% | sil% | r_key | r_lip | open% | chg/s | still% "
        "| opn→0% | ov→0% | r_key_sp |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for label, src, s in run(args.subset):
        v = [s[c] for c in COLS]
        print(
            f"| {label} | {src} | {100 * v[0]:.0f} | {100 * v[1]:.0f} | {v[2]:.2f} | {v[3]:.2f} "
            f"| {100 * v[4]:.0f} | {v[5]:.1f} | {100 * v[6]:.0f} | {100 * v[7]:.0f} "
            f"| {100 * v[8]:.0f} | {v[9]:.2f} |"
        )


if __name__ == "__main__":
    main()
