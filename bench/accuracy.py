"""Accuracy benchmark: run lipstream filters and baselines over the corpus, print tables.

    python -m bench.accuracy [--filters reference,offline,streaming,flap] [--lookahead 120]
                             [--subset synthetic|natural|all] [--fps 24]
                             [--out bench/out/accuracy.json]

Filters: the core's `reference` (paper §3.2 as printed), `offline`, `streaming` (with
--lookahead ms, default: the core's), and bench's `flap` (energy lip-flap, bench/baselines.py).
Groups: source x language x gender, plus per source and overall. Metric definitions:
bench/metrics.py.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench import metrics
from bench.baselines import energy_flap
from lipstream.core.params import DEFAULT_FPS
from training.corpus import REPO_ROOT, SUBSETS, Utterance, load_corpus

CORE_FILTERS = ("reference", "eq2", "offline", "streaming")
BENCH_FILTERS = ("flap",)
#: --known-gender: tell the engine each voice's gender instead of gender=auto.
KNOWN_GENDER = False
DEFAULT_FILTERS = "reference,eq2,offline,streaming,flap"

COLUMNS: tuple[tuple[str, str, str], ...] = (
    # (summary key, header, format)
    ("closure_recall", "close%", "pct"),
    ("silence_closed", "sil%", "pct"),
    ("r_key", "r_key", "f2"),
    ("r_lip", "r_lip", "f2"),
    ("open_vowel_reach", "open%", "pct"),
    ("changes_per_s", "chg/s", "f1"),
    ("motionless_share", "still%", "pct"),
    ("lag_ms_lip", "lag", "int"),
    ("viseme_accuracy", "vis%", "pct"),
    ("open_shown_closed", "opn→0%", "pct"),
    ("open_vowel_closed", "ov→0%", "pct"),
    ("partly_share", "key1%", "pct"),
    ("r_key_speech", "r_key_sp", "f2"),
)


def _import_core() -> Any:
    try:
        from lipstream.core.analyze import analyze_samples
    except ImportError:
        sys.path.insert(0, str(REPO_ROOT / "service"))
        from lipstream.core.analyze import analyze_samples
    return analyze_samples


def run_filter(
    name: str, utt: Utterance, fps: int, lookahead_ms: float | None, tuning: dict[str, Any]
) -> list[dict[str, Any]]:
    samples, sr = utt.read()
    if name == "flap":
        return energy_flap(samples, sr, fps)
    analyze = _import_core()
    gender = utt.gender if KNOWN_GENDER and utt.gender in ("male", "female") else "auto"
    kwargs: dict[str, Any] = dict(fps=fps, gender=gender, filter=name, **tuning)
    if name == "streaming":
        kwargs["lookahead_ms"] = lookahead_ms
    result = analyze(samples, sr, **kwargs)
    frames: list[dict[str, Any]] = result.to_json()["frames"]
    return frames


def _fmt(value: Any, kind: str) -> str:
    if value is None:
        return "-"
    if kind == "pct":
        return f"{100 * value:.0f}"
    if kind == "f2":
        return f"{value:.2f}"
    if kind == "f1":
        return f"{value:.1f}"
    return f"{value:+.0f}"


def group_keys(u: Utterance) -> list[tuple[str, str, str]]:
    return [(u.source, u.language, u.gender), (u.source, "*", "*"), ("*", "*", "*")]


def print_tables(
    results: dict[str, dict[tuple[str, str, str], dict[str, Any]]], filters: Sequence[str]
) -> None:
    groups = sorted({g for r in results.values() for g in r}, key=lambda g: (g.count("*"), g))
    for key, header, kind in COLUMNS:
        print(f"\n## {header}  ({key})")
        print(
            f"{'source':9s} {'lang':4s} {'gender':7s} {'n':>4s} "
            + " ".join(f"{f:>10s}" for f in filters)
        )
        for g in groups:
            n = next((results[f][g]["utterances"] for f in filters if g in results[f]), 0)
            cells = " ".join(f"{_fmt(results[f].get(g, {}).get(key), kind):>10s}" for f in filters)
            print(f"{g[0]:9s} {g[1]:4s} {g[2]:7s} {n:4d} {cells}")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--filters", default=DEFAULT_FILTERS)
    ap.add_argument("--lookahead", type=float, default=None, help="streaming look-ahead, ms")
    ap.add_argument("--subset", choices=SUBSETS, default="all")
    ap.add_argument("--fps", type=int, default=DEFAULT_FPS)
    ap.add_argument("--language", default=None, help="only this language (en, cmn, ja, ms)")
    ap.add_argument(
        "--tune",
        action="append",
        default=[],
        metavar="NAME=JSON",
        help="extra core tuning override, e.g. --tune smoothing=5 (repeatable)",
    )
    ap.add_argument("--out", type=Path, default=REPO_ROOT / "bench" / "out" / "accuracy.json")
    ap.add_argument("--known-gender", action="store_true", help="pass each voice's gender")
    ap.add_argument(
        "--training-families",
        default=None,
        metavar="F,F",
        help="score the training speech of these families (training.speech, e.g. "
        "festival-diphone,flite-cg: voices no key-image rule was designed on) instead of the "
        "benchmark corpus; groups are then family × language × gender",
    )
    args = ap.parse_args(argv)
    global KNOWN_GENDER
    KNOWN_GENDER = args.known_gender

    filters = [f.strip() for f in args.filters.split(",") if f.strip()]
    for f in filters:
        if f not in CORE_FILTERS + BENCH_FILTERS:
            ap.error(f"filter={f!r} not in {CORE_FILTERS + BENCH_FILTERS}")
    tuning: dict[str, Any] = {}
    for item in args.tune:
        name, _, raw = item.partition("=")
        try:
            tuning[name] = json.loads(raw)
        except json.JSONDecodeError:
            tuning[name] = raw

    if args.training_families:
        from dataclasses import replace

        from training.speech import load_training

        fams = [f.strip() for f in args.training_families.split(",") if f.strip()]
        utts = [replace(u, source=u.family) for u in load_training(families=fams)]
    else:
        utts = load_corpus(args.subset)
    if args.language:
        utts = [u for u in utts if u.language == args.language]
    per_utt: dict[str, dict[str, dict[str, Any]]] = {}
    results: dict[str, dict[tuple[str, str, str], dict[str, Any]]] = {}
    confusions: dict[str, Any] = {}
    for f in filters:
        t0 = time.perf_counter()
        buckets: dict[tuple[str, str, str], list[metrics.Score]] = {}
        per_utt[f] = {}
        for u in utts:
            frames = run_filter(f, u, args.fps, args.lookahead, tuning)
            s = metrics.score_utterance(frames, u, args.fps)
            summ = s.summary()
            summ["lag_ms_lip"] = metrics.best_lag_ms(s.lag_curves_lip[0])
            summ["lag_ms_key"] = metrics.best_lag_ms(s.lag_curves_key[0])
            per_utt[f][u.id] = summ
            for g in group_keys(u):
                buckets.setdefault(g, []).append(s)
        results[f] = {g: metrics.aggregate(v).summary() for g, v in buckets.items()}
        allconf = metrics.aggregate(buckets[("*", "*", "*")]).viseme_confusion
        confusions[f] = metrics.confusion_table(allconf) if allconf else None
        print(f"[{f}: {len(utts)} utterances in {time.perf_counter() - t0:.1f} s]", file=sys.stderr)

    print_tables(results, filters)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "fps": args.fps,
        "subset": args.subset,
        "lookahead_ms": args.lookahead,
        "tuning": tuning,
        "filters": filters,
        "groups": {f: {"/".join(g): v for g, v in results[f].items()} for f in filters},
        "viseme_confusion": confusions,
        "utterances": per_utt,
    }
    args.out.write_text(json.dumps(payload, indent=1))
    print(f"\nwritten {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
