"""Viseme benchmark: the 8 lip-shape classes (+ silent) of Loh & Shaharuddin per frame, vs phones.

    python -m bench.visemes [--subset synthetic|natural|all] [--lookahead MS] [--fps 24]
                            [--model PATH] [--no-key-rules] [--out bench/out/visemes.json]

Runs the engine's own Session (`training.engine.run_engine`: the stages the server runs,
the viseme stage beside the filter) and scores each frame's class against the viseme of
the phone at the frame's time (training/data/phones.json, Fig. 17 of the paper).  Reports,
per source × language × gender: accuracy on speech frames (truth not silent), accuracy on
all frames, per-class recall and the confusion matrix.  The packaged model is trained
(training/visemes.py) on espeak-ng voices and sentences that this corpus does not contain,
so every figure here is on held-out voices (and held-out texts); the natural recordings
are never trained on.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from bench.form import HEADER as FORM_HEADER
from bench.form import FormScore
from bench.form import row as form_row
from lipstream.core.params import DEFAULT_FPS
from lipstream.core.visemes import CLASSES, KEY_RULES, VisemeModel
from training.corpus import REPO_ROOT, SUBSETS, Utterance, load_corpus
from training.engine import run_engine
from training.form import frame_truth as form_frame_truth
from training.visemes import ABBR, SPEECH_CLASSES, Confusion, summarise, truth_labels

#: The targets: 8-class frame accuracy on held-out voices (speech frames), and no class
#: recalled less often than this.
GOAL_ACCURACY = 0.60
GOAL_MIN_RECALL = 0.35


# ------------------------------------------------------------------------ scoring


def add_confusion(conf: Confusion, truth: Sequence[str | None], pred: Sequence[str]) -> None:
    for a, b in zip(truth, pred, strict=True):
        if a is None:
            continue
        row = conf.setdefault(a, {})
        row[b] = row.get(b, 0) + 1


def matrix(conf: Confusion) -> list[list[int]]:
    return [[int(conf.get(a, {}).get(b, 0)) for b in CLASSES] for a in CLASSES]


def group_keys(u: Utterance) -> list[tuple[str, str, str]]:
    return [
        (u.source, u.language, u.gender),
        (u.source, u.language, "*"),
        (u.source, "*", u.gender),
        (u.source, "*", "*"),
        ("*", "*", "*"),
    ]


def evaluate(
    utts: Sequence[Utterance],
    *,
    fps: int = DEFAULT_FPS,
    lookahead_ms: float | None = None,
    model: VisemeModel | None = None,
    key_rules: bool = True,
    forms: dict[tuple[str, str, str], FormScore] | None = None,
) -> dict[tuple[str, str, str], Confusion]:
    """Confusions per group (see :func:`group_keys`) over `utts`, with the viseme model
    ``model`` (None: the packaged one), its key rules on or off; with `forms`, the mouth
    form's scores per group are put there."""
    rules = None if key_rules else {k: False for k in KEY_RULES}
    groups: dict[tuple[str, str, str], Confusion] = {}
    for u in utts:
        samples, sr = u.read()
        frames = run_engine(
            samples, sr, fps=fps, lookahead_ms=lookahead_ms, viseme_model=model, key_rules=rules
        )
        frames = [f for f in frames if f.ef.index / fps < u.duration]
        truth = truth_labels(u, len(frames), fps)
        pred = [f.viseme for f in frames]
        for g in group_keys(u):
            add_confusion(groups.setdefault(g, {}), truth, pred)
        if forms is not None:
            one = FormScore()
            one.add(
                form_frame_truth(u.phones, len(frames), fps), np.array([f.form for f in frames])
            )
            for g in group_keys(u):
                forms.setdefault(g, FormScore()).merge(one)
    return groups


# ------------------------------------------------------------------------ printing
def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.0f}"


def table_rows(groups: dict[tuple[str, str, str], Confusion]) -> list[str]:
    """Markdown rows: group, frames, speech acc, all acc, balanced, min recall, recalls."""
    head = (
        "| source | lang | gender | speech frames | speech acc % | all acc % | bal. acc % |"
        " min recall % | " + " | ".join(ABBR[c] for c in CLASSES) + " |"
    )
    rows = [head, "|" + "---|" * (8 + len(CLASSES))]
    order = sorted(groups, key=lambda g: (g[0] == "*", g[0], g[1] == "*", g[1], g[2] == "*", g[2]))
    for g in order:
        s = summarise(groups[g])
        rec = " | ".join(_pct(s["recall"][c]) for c in CLASSES)
        rows.append(
            f"| {g[0]} | {g[1]} | {g[2]} | {s['speech_frames']} | {_pct(s['speech_accuracy'])} |"
            f" {_pct(s['all_accuracy'])} | {_pct(s['balanced_accuracy'])} |"
            f" {_pct(s['min_recall'])} | {rec} |"
        )
    return rows


def confusion_rows(conf: Confusion) -> list[str]:
    """Markdown confusion matrix, rows = truth, columns = predicted, with row recall."""
    rows = ["| truth \\ pred | " + " | ".join(ABBR[c] for c in CLASSES) + " | recall % |"]
    rows.append("|" + "---|" * (len(CLASSES) + 2))
    for a, r in zip(CLASSES, matrix(conf), strict=True):
        n = sum(r)
        rec = _pct(r[CLASSES.index(a)] / n) if n else "-"
        rows.append(f"| {ABBR[a]} | " + " | ".join(str(v) for v in r) + f" | {rec} |")
    return rows


# ------------------------------------------------------------------------ leave one out
#: Fig. 17's classes in the four groups of the earlier studies (closed, spread, neutral,
#: rounded); a `silent` guess on a speech frame counts as closed.
GROUP4: dict[str, str] = {
    "closed": "closed",
    "silent": "closed",
    "strongly_spread": "spread",
    "spread": "spread",
    "tightly_spread": "spread",
    "neutral": "neutral",
    "strongly_rounded": "rounded",
    "rounded": "rounded",
    "tightly_rounded": "rounded",
}
#: Goals of the leave-one-source-out table (speech frames).
GOAL_LOSO_ACCURACY = 0.60
GOAL_LOSO_MIN_RECALL = 0.30
GOAL_GROUPED = 0.75


def grouped_accuracy(conf: Confusion) -> float | None:
    """4-way accuracy (GROUP4) over speech frames of a confusion."""
    n = ok = 0
    for t in SPEECH_CLASSES:
        for p, k in conf.get(t, {}).items():
            n += k
            ok += k * (GROUP4[t] == GROUP4[p])
    return ok / n if n else None


#: The natural recordings are cross-validated by speaker in three folds (a speaker is never
#: in its own fold's training): the Japanese speaker; the two English readers of long
#: passages; the short recordings of the other five speakers.
NATURAL_FOLDS: tuple[tuple[str, ...], ...] = (
    ("objteach-ja",),
    ("mfa-michael", "librivox-sns01"),
    ("aishell3-SSB0005", "aishell3-SSB1624", "praatio-bobby", "praatio-mary", "praatio-damon"),
)


def held_out_groups(families: Sequence[str], natural: set[str]) -> list[tuple[str, list[str]]]:
    """The leave-one-source-out folds: (name, families held out together).

    Each synthetic family alone; the natural speaker groups in NATURAL_FOLDS (any natural
    group not listed there is a fold of its own)."""
    folds = [(f, [f]) for f in sorted(families) if f not in natural]
    listed = set()
    for group in NATURAL_FOLDS:
        present = [f for f in group if f in families]
        listed |= set(group)
        if present:
            folds.append(("natural: " + " + ".join(present), present))
    folds += [(f, [f]) for f in sorted(natural & set(families) - listed)]
    return folds


def form_score(f: Any, form: npt.NDArray[np.float64]) -> FormScore:
    """Form scores of predicted forms ``form`` against the truth of `f`'s speech frames
    (training.form; scored by bench.form), per utterance."""
    sil = CLASSES.index("silent")
    speech = (f.y >= 0) & (f.y != sil)
    truth = np.where(speech, f.form, np.nan)
    s = FormScore()
    starts = np.flatnonzero(np.r_[True, f.utt[1:] != f.utt[:-1]])
    for a, b in zip(starts, [*starts[1:], len(f.utt)], strict=True):
        s.add(truth[a:b], form[a:b])
    return s


def loso(
    feats: Any,
    natural_families: set[str],
    *,
    epochs: int | None = None,
    augment_tag: str = "",
    forms: dict[str, FormScore] | None = None,
) -> dict[str, Confusion]:
    """Leave-one-source-out: for each family, a model trained on all others (and on no
    voice that shares a speaker with it), scored on it.  `feats` is a
    training.visemes.Features over the training speech; returns confusions by family
    plus "natural (by speaker)" pooled over the natural groups.  With `forms`, the mouth
    form's scores of each fold (and of the natural groups pooled) are put there."""
    from training.speech import SHARED_SPEAKERS
    from training.visemes import EPOCHS, predict_with_form, train

    shared: dict[str, set[str]] = {}
    for group in SHARED_SPEAKERS:
        for v in group:
            shared.setdefault(v, set()).update(group)
    out: dict[str, Confusion] = {}
    pooled: Confusion = {}
    for name, held in held_out_groups(sorted(set(feats.family.tolist())), natural_families):
        test = np.isin(feats.family, held)
        held_voices = set(feats.voice[test].tolist())
        blocked = set().union(*(shared.get(v, {v}) for v in held_voices))
        train_mask = ~test & ~np.isin(feats.voice, sorted(blocked))
        t0 = time.perf_counter()
        model = train(feats.take(train_mask), epochs=epochs or EPOCHS, seed=0)
        sub = feats.take(test)
        conf: Confusion = {}
        labels, form = predict_with_form(model, sub)
        add_confusion(conf, [None if y < 0 else CLASSES[int(y)] for y in sub.y], labels)
        out[name] = conf
        if forms is not None:
            forms[name] = form_score(sub, form)
            if set(held) <= natural_families:
                forms.setdefault("natural (by speaker)", FormScore()).merge(forms[name])
        if set(held) <= natural_families:
            for t, row in conf.items():
                dst = pooled.setdefault(t, {})
                for p, k in row.items():
                    dst[p] = dst.get(p, 0) + k
        s = summarise(conf)
        print(
            f"[held out {name}: {s['speech_frames']} speech frames,"
            f" {time.perf_counter() - t0:.0f} s]",
            file=sys.stderr,
        )
    if pooled:
        out["natural (by speaker)"] = pooled
    return out


def loso_rows(folds: dict[str, Confusion]) -> list[str]:
    """Markdown rows of the leave-one-source-out table."""
    head = (
        "| held out | speech frames | speech acc % | 4-way % | min recall % | "
        + " | ".join(ABBR[c] for c in SPEECH_CLASSES)
        + " |"
    )
    rows = [head, "|" + "---|" * (5 + len(SPEECH_CLASSES))]
    for name, conf in folds.items():
        s = summarise(conf)
        rec = " | ".join(_pct(s["recall"][c]) for c in SPEECH_CLASSES)
        rows.append(
            f"| {name} | {s['speech_frames']} | {_pct(s['speech_accuracy'])} |"
            f" {_pct(grouped_accuracy(conf))} | {_pct(s['min_recall'])} | {rec} |"
        )
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--subset", choices=SUBSETS, default="all")
    ap.add_argument("--lookahead", type=float, default=None, help="look-ahead ms (core default)")
    ap.add_argument("--fps", type=int, default=DEFAULT_FPS)
    ap.add_argument("--language", default=None, help="only this language (en, cmn, ja, ms)")
    ap.add_argument("--model", type=Path, default=None, help="model JSON (default: packaged)")
    ap.add_argument("--no-key-rules", action="store_true", help="ignore the key image")
    ap.add_argument("--out", type=Path, default=REPO_ROOT / "bench" / "out" / "visemes.json")
    ap.add_argument(
        "--loso",
        type=int,
        default=0,
        metavar="AUGMENT",
        help="run the leave-one-source-out table (training speech with AUGMENT copies, -1: "
        "skip it) before the packaged model's table; default 0 copies",
    )
    ap.add_argument("--epochs", type=int, default=None, help="training epochs per fold")
    args = ap.parse_args(argv)

    loso_out: dict[str, Any] = {}
    if args.loso >= 0:
        from training.speech import load_training
        from training.visemes import extract

        t0 = time.perf_counter()
        utts = load_training(augment=args.loso)
        natural = {u.family for u in utts if u.source == "natural"}
        feats = extract(utts, fps=args.fps, lookahead_ms=args.lookahead)
        form_folds: dict[str, FormScore] = {}
        folds = loso(feats, natural, epochs=args.epochs, forms=form_folds)
        print(f"[leave-one-source-out in {time.perf_counter() - t0:.0f} s]", file=sys.stderr)
        print("## Leave one source out (speech frames)\n")
        print("\n".join(loso_rows(folds)))
        print("\n## Mouth form, leave one source out (speech frames)\n")
        print(FORM_HEADER)
        print("\n".join(form_row(name, s) for name, s in form_folds.items()))
        print()
        loso_out = {
            name: {**summarise(c), "grouped_accuracy": grouped_accuracy(c), "confusion": matrix(c)}
            for name, c in folds.items()
        }

    model = None
    if args.model is not None:
        model = VisemeModel.from_json(json.loads(args.model.read_text(encoding="utf-8")))
    utts = load_corpus(args.subset)
    if args.language:
        utts = [u for u in utts if u.language == args.language]
    t0 = time.perf_counter()
    form_groups: dict[tuple[str, str, str], FormScore] = {}
    groups = evaluate(
        utts,
        fps=args.fps,
        lookahead_ms=args.lookahead,
        model=model,
        key_rules=not args.no_key_rules,
        forms=form_groups,
    )
    print(f"[{len(utts)} utterances in {time.perf_counter() - t0:.1f} s]", file=sys.stderr)
    print("\n".join(table_rows(groups)))
    print("\nmouth form (the packaged model)\n")
    print(FORM_HEADER.replace("held out", "group"))
    print("\n".join(form_row("/".join(g), form_groups[g]) for g in sorted(form_groups)))
    for g in sorted(k for k in groups if k[1] == "*" and k[2] == "*"):
        print(f"\nconfusion {g[0]} (rows truth, columns predicted)")
        print("\n".join(confusion_rows(groups[g])))
    overall = summarise(groups[("*", "*", "*")])
    syn = groups.get(("synthetic", "*", "*"))
    if syn is not None:
        s = summarise(syn)
        ok = (s["speech_accuracy"] or 0) >= GOAL_ACCURACY and (
            s["min_recall"] or 0
        ) >= GOAL_MIN_RECALL
        print(
            f"\nsynthetic held-out: speech acc {_pct(s['speech_accuracy'])} % (goal ≥ 60),"
            f" min recall {_pct(s['min_recall'])} % (goal ≥ 35): {'met' if ok else 'NOT met'}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "fps": args.fps,
        "subset": args.subset,
        "lookahead_ms": args.lookahead,
        "model": str(args.model) if args.model else "packaged",
        "key_rules": not args.no_key_rules,
        "classes": list(CLASSES),
        "groups": {
            "/".join(g): {**summarise(c), "confusion": matrix(c)} for g, c in groups.items()
        },
        "overall": overall,
        "loso": loso_out,
    }
    args.out.write_text(json.dumps(payload, indent=1))
    print(f"written {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
