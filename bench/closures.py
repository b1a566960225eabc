"""Lip closures heard in the audio (D11): the packaged model's held-out figures.

    python -m bench.closures           # leave one source out: closures per phone, language

For each synthesiser family and each natural speaker fold (the folds of `bench.visemes`), a
model trained on everything else (`training.closures.fit`; no voice sharing a speaker with
the held-out group) runs inside the engine (`training.engine.run_engine`, the Session) on
the held-out utterances (key images as the stream gives them); the same utterances without
D11 beside it.  Columns: bilabial closure events shown closed (all, p, b, m;
`bench.metrics.closure_recall`), partly-open-or-open speech frames shown closed, open
vowels shown closed, silence closed, r of `lip_height`.  Then the held-out figures per
language (every fold's held-out utterances pooled).  `python -m training.closures` trains
the packaged model.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from bench import metrics
from bench.visemes import held_out_groups
from lipstream.core import labial
from training.closures import FPS, fit, utterance_rows
from training.corpus import Utterance
from training.engine import Decided, run_engine


def frame_dicts(frames: Sequence[Decided], fps: int = FPS) -> list[dict[str, Any]]:
    """Engine frames as the metrics read them (``time``, ``key``, ``lip_height``)."""
    return [
        {"time": f.ef.index / fps, "key": f.key, "lip_height": f.lip, "viseme": f.viseme}
        for f in frames
    ]


# ------------------------------------------------------------------------ held out
Result = tuple[metrics.Score, dict[str, tuple[int, int]]]


def _run(u: Utterance, model: labial.LabialModel | None) -> Result:
    """One utterance through the engine (D11 with ``model``, or off): its scores."""
    x, sr = u.read()
    fr = (
        run_engine(x, sr, labial_closure=False)
        if model is None
        else run_engine(x, sr, labial=model)
    )
    frames = [f for f in frame_dicts(fr) if f["time"] < u.duration]
    return (
        metrics.score_utterance(frames, u, FPS),
        metrics.closure_recall_by_phone(frames, u.phones, FPS),
    )


def _summary(results: Sequence[Result]) -> dict[str, Any]:
    s: dict[str, Any] = metrics.aggregate([r[0] for r in results]).summary()
    by_phone: dict[str, tuple[int, int]] = {}
    for _, bp in results:
        for ph, (h, n) in bp.items():
            h0, n0 = by_phone.get(ph, (0, 0))
            by_phone[ph] = (h0 + h, n0 + n)
    s["by_phone"] = by_phone
    return s


def _pct(x: Any) -> str:
    return "-" if x is None else f"{100 * float(x):.0f}"


def _phone(s: dict[str, Any], ph: str) -> str:
    h, n = s["by_phone"].get(ph, (0, 0))
    return f"{100 * h / n:.0f} ({n})" if n else "-"


HEAD = (
    "| held out | D11 | closed % | p | b | m | opn→0 % | ov→0 % | sil % | r_lip |\n"
    "|---|---|---|---|---|---|---|---|---|---|"
)


def _row(name: str, tag: str, s: dict[str, Any]) -> str:
    r = s["r_lip"]
    return (
        f"| {name} | {tag} | {_pct(s['closure_recall'])} | {_phone(s, 'p')} | {_phone(s, 'b')} |"
        f" {_phone(s, 'm')} | {_pct(s['open_shown_closed'])} | {_pct(s['open_vowel_closed'])} |"
        f" {_pct(s['silence_closed'])} | {'-' if r is None else f'{float(r):.2f}'} |"
    )


def cmd_loso() -> int:
    from training.speech import SHARED_SPEAKERS, load_training

    utts = load_training()
    natural = {u.family for u in utts if u.source == "natural"}
    fam = np.array([u.family for u in utts])
    voice = np.array([u.voice for u in utts])
    shared: dict[str, set[str]] = {}
    for group in SHARED_SPEAKERS:
        for v in group:
            shared.setdefault(v, set()).update(group)
    t0 = time.perf_counter()
    parts = [utterance_rows(u) for u in utts]
    print(
        f"[features of {len(utts)} utterances: {time.perf_counter() - t0:.0f} s]", file=sys.stderr
    )
    rows = [HEAD]
    done: list[tuple[Utterance, Result, Result]] = []  # (utterance, D11 off, D11 on)
    natural_on: list[Result] = []
    natural_off: list[Result] = []
    for name, held in held_out_groups(sorted(set(fam.tolist())), natural):
        test = np.isin(fam, held)
        blocked = set().union(*(shared.get(v, {v}) for v in set(voice[test].tolist())))
        train_utts = ~test & ~np.isin(voice, sorted(blocked))
        model = fit([p for p, ok in zip(parts, train_utts, strict=True) if ok])
        sub = [u for u, ok in zip(utts, test, strict=True) if ok]
        res = [(u, _run(u, None), _run(u, model)) for u in sub]
        done += res
        if set(held) <= natural:
            natural_off += [r[1] for r in res]
            natural_on += [r[2] for r in res]
        rows.append(_row(name, "off", _summary([r[1] for r in res])))
        rows.append(_row(name, "on", _summary([r[2] for r in res])))
        print(rows[-2] + "\n" + rows[-1], file=sys.stderr, flush=True)
    rows.append(_row("natural (by speaker)", "off", _summary(natural_off)))
    rows.append(_row("natural (by speaker)", "on", _summary(natural_on)))
    print("\n".join(rows))
    print("\nPer language (every held-out utterance, scored with its fold's model):\n")
    print(HEAD.replace("held out", "language"))
    for lang in sorted({u.language for u, _, _ in done}):
        sub = [r for r in done if r[0].language == lang]
        print(_row(lang, "off", _summary([r[1] for r in sub])))
        print(_row(lang, "on", _summary([r[2] for r in sub])))
    print(f"\n[leave one source out: {time.perf_counter() - t0:.0f} s]", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    ).parse_args(argv)
    return cmd_loso()


if __name__ == "__main__":
    raise SystemExit(main())
