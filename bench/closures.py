"""Lip closures heard in the audio (D11): train the packaged model, and its held-out figures.

    python -m bench.closures train     # rebuilds service/lipstream/data/labial_model.json
    python -m bench.closures loso      # leave one source out: closures per phone, language

The model (:mod:`lipstream.core.labial`) is a logistic regression over each frame's cues,
fitted on every speech frame of the training speech (`bench.training_data.load_training`:
espeak-ng, festival and flite voices with exact phone times, and the natural recordings;
MBROLA never) to tell frames inside p, b, m from all other speech frames, classes
balanced.  Its two thresholds are fixed here (:data:`ON`, :data:`REOPEN`), chosen on the
festival/flite/espeak training voices before any held-out figure was made.

``loso``: for each synthesiser family and each natural speaker fold (the folds of
`bench.visemes`), a model trained on everything else (no voice sharing a speaker with the
held-out group) runs inside the real engine on the held-out utterances (key images as the
stream gives them); the same utterances without D11 beside it.  Columns: bilabial closure
events shown closed (all, p, b, m; `bench.metrics.closure_recall`), partly-open-or-open
speech frames shown closed, open vowels shown closed, silence closed, r of `lip_height`.
Then the held-out figures per language (every fold's held-out utterances pooled).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from bench import metrics
from bench.corpus import REPO_ROOT, Utterance
from bench.visemes import EngineFrame, held_out_groups, run_engine
from lipstream.core import kernels, labial
from lipstream.core.lipheight import elt_fields
from lipstream.core.params import DEFAULT_FPS, make_params

FloatArray = npt.NDArray[np.float64]
MODEL_PATH = REPO_ROOT / "service" / "lipstream" / "data" / "labial_model.json"
#: A run of frames at least this likely closes (on its first frame) if at least LOW_MIN of
#: its energy is below 400 Hz; a D4 closure less likely than REOPEN stays open.  Chosen
#: on the festival/flite/espeak families held out in turn, before the natural speakers'
#: figures were made.
ON = 0.6
REOPEN = 0.3
LOW_MIN = 0.7
#: LogisticRegression's inverse regularisation.
C = 0.3
FPS = DEFAULT_FPS


def frame_dicts(frames: Sequence[EngineFrame], fps: int = FPS) -> list[dict[str, Any]]:
    """Engine frames as the metrics read them (``time``, ``key``, ``lip_height``)."""
    return [
        {"time": f.ef.index / fps, "key": f.key, "lip_height": f.lip, "viseme": f.viseme}
        for f in frames
    ]


def utterance_rows(u: Utterance) -> dict[str, npt.NDArray[Any]]:
    """One utterance's per-frame cues before normalisation (``rows``), its frames'
    silence flags, which frames are inside p/b/m (``y``) and which are speech."""
    x, sr = u.read()
    efs = [f.ef for f in run_engine(x, sr, labial_closure=False)]
    fields = elt_fields(efs)
    rows = labial.row_cues(fields, np.array([e.bands for e in efs], np.float64))
    idx = metrics._phone_index(u.phones, np.arange(len(efs)) / FPS)
    kind = np.array(["silence" if i < 0 else u.phones[int(i)].cls.kind for i in idx])
    silence = fields[:, kernels.E_SILENCE] != 0.0
    speech = (kind != "silence") & (kind != "noise") & ~silence
    return {"rows": rows, "silence": silence, "y": kind == "bilabial", "speech": speech}


def row_mean(parts: Sequence[dict[str, npt.NDArray[Any]]]) -> FloatArray:
    """The mean per-frame cues over the speech frames (not flagged silence) of `parts`:
    where a stream's running mean starts."""
    rows = np.concatenate([p["rows"][~p["silence"], : labial.N_NORM] for p in parts])
    rows = rows[np.isfinite(rows).all(axis=1)]
    out: FloatArray = rows.mean(axis=0)
    return out


def features(part: dict[str, npt.NDArray[Any]], mean: FloatArray) -> FloatArray:
    """The features the engine's LabialStage computes for one utterance (default
    look-ahead, 24 fps), its running mean starting at `mean`."""
    k = FPS / 24
    rows, _, _ = labial.normalise_rows(
        part["rows"], ~part["silence"], mean, labial.NORM_PRIOR_24 * k, labial.NORM_MEMORY_24 * k
    )
    reach = min(1, make_params().lookahead_frames)  # LabialStage's reach at the default
    return labial.features(rows, 0, np.arange(len(rows), dtype=np.int64), reach)


def fit(parts: Sequence[dict[str, npt.NDArray[Any]]]) -> labial.LabialModel:
    """The logistic regression on the speech frames of `parts`, as served."""
    from sklearn.linear_model import LogisticRegression

    mean0 = row_mean(parts)
    xs = [features(p, mean0) for p in parts]
    x = np.concatenate([f[p["speech"]] for f, p in zip(xs, parts, strict=True)])
    y = np.concatenate([p["y"][p["speech"]] for p in parts])
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale = np.where(scale > 1e-6, scale, 1.0)
    clf = LogisticRegression(C=C, max_iter=3000, class_weight="balanced")
    clf.fit((x - mean) / scale, y)
    model = labial.LabialModel(
        mean,
        scale,
        clf.coef_[0].astype(np.float64),
        float(clf.intercept_[0]),
        ON,
        REOPEN,
        LOW_MIN,
        mean0,
    )
    return labial.LabialModel.from_json(model.to_json())  # rounded as the JSON holds it


def _git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=REPO_ROOT, capture_output=True, text=True, timeout=10, check=False,
        )  # fmt: skip
        return out.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def cmd_train() -> int:
    from bench.training_data import load_training

    t0 = time.perf_counter()
    utts = load_training()
    parts = [utterance_rows(u) for u in utts]
    model = fit(parts)
    meta = {
        "trained_on": sorted({u.family or u.source for u in utts}),
        "utterances": len(utts),
        "speech_frames": int(sum(p["speech"].sum() for p in parts)),
        "bilabial_frames": int(sum((p["y"] & p["speech"]).sum() for p in parts)),
        "git_commit": _git_commit(),
        "command": "python -m bench.closures train",
    }
    MODEL_PATH.write_text(json.dumps(model.to_json(meta), indent=1) + "\n", encoding="utf-8")
    print(f"written {MODEL_PATH} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    return 0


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
    from bench.training_data import SHARED_SPEAKERS, load_training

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
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("what", choices=("train", "loso"))
    args = ap.parse_args(argv)
    return cmd_train() if args.what == "train" else cmd_loso()


if __name__ == "__main__":
    raise SystemExit(main())
