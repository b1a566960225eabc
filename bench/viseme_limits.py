"""What caps the lip-shape and closure figures: the measurements behind bench/RESULTS.md,
"What caps these figures" and "A sharper bilabial cue".

    python -m bench.viseme_limits within [--families flite-cg,festival-diphone,objteach-ja]
    python -m bench.viseme_limits closures

``within``: for each named training family, its utterances in four folds (seeded); each
fold is scored with the packaged training recipe (``training.visemes.train``) fitted
(a) on that family's other utterances only (its own voices, other sentences), (b) on
every other family (the voice never heard, as in the leave-one-source-out table).  Speech
frames, 8 classes, mean over the first two folds.  If (a) stays under 60 %, the cues and
the truth table cap a voice-independent model below the goal whatever the training speech.

``closures``: can the place of a closure be told from its cues?  Every speech frame the
streaming engine closes or flags as a D4 closure, from the festival/flite training voices
(train) and the benchmark corpus (test); a logistic regression on the formant transitions
(log F1 / F2 of frames t−3 … t+1, i.e. within the look-ahead), the band balance (above
1 kHz, above 3 kHz and 500–2000 Hz against below 500 Hz) and the power relative to the
speech level over the same frames tells bilabial closures from the others (t, d, k, n, s
...); prints its ROC AUC.  Then the simple "labial dip" rule (energy above 1 kHz a local
minimum at least D dB under its maximum over the previous 250 ms) added to the key
images' closures: closure recall and wrongly closed frames, before and after; and which
phones today's wrongly closed frames are in.
"""

from __future__ import annotations

import argparse
from collections import Counter
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from bench.metrics import merge_runs
from training.corpus import Utterance, load_corpus, phone_index
from training.engine import run_engine

FloatArray = npt.NDArray[np.float64]
FESTIVAL_FLITE = (
    "festival-diphone",
    "festival-hts",
    "festival-clunits",
    "flite-diphone",
    "flite-cg",
)
FPS = 24


# ------------------------------------------------------------------------ within
def within(families: Sequence[str]) -> None:
    from lipstream.core.visemes import CLASSES
    from training.speech import load_training
    from training.visemes import extract, predict, train

    feats = extract(load_training())
    sil = CLASSES.index("silent")
    for fam in families:
        ids = sorted(set(feats.utt[feats.family == fam].tolist()))
        if len(ids) < 4:
            print(f"{fam}: {len(ids)} utterances, too few for four folds")
            continue
        order = np.random.default_rng(0).permutation(len(ids))
        folds = [[ids[i] for i in order[k::4]] for k in range(4)]
        own, other = [], []
        infam = feats.family == fam
        for fold in folds[:2]:
            test = np.isin(feats.utt, fold)
            sub = feats.take(test)
            speech = (sub.y >= 0) & (sub.y != sil)
            for mask, acc in ((infam & ~test, own), (~infam, other)):
                pred = np.array([CLASSES.index(c) for c in predict(train(feats.take(mask)), sub)])
                acc.append(float((pred[speech] == sub.y[speech]).mean()))
        print(
            f"| {fam} | {len(ids)} | {100 * np.mean(own):.1f} | {100 * np.mean(other):.1f} |",
            flush=True,
        )


# ------------------------------------------------------------------------ closures
def _frames(utts: Sequence[Utterance]) -> dict[str, npt.NDArray[np.generic]]:
    cols: dict[str, list[object]] = {
        k: [] for k in ("utt", "key", "closure", "silence", "f1", "f2", "rel", "bands")
    }
    kinds: list[str] = []
    labels: list[str] = []
    events: list[int] = []
    for ui, u in enumerate(utts):
        x, sr = u.read()
        fr = run_engine(x, sr)
        t = np.arange(len(fr)) / FPS
        idx = phone_index(u.phones, t)
        ev = np.full(len(fr), -1)
        for k, (a, b) in enumerate(merge_runs(u.phones, "is_bilabial")):
            if b - a < 1 / FPS:  # as bench.metrics.closure_recall widens short events
                mid = 0.5 * (a + b)
                a, b = mid - 0.5 / FPS, mid + 0.5 / FPS
            ev[(t >= a) & (t < b)] = k + 100_000 * ui
        for j, f in enumerate(fr):
            e = f.ef
            cols["utt"].append(ui)
            cols["key"].append(f.key)
            cols["closure"].append(e.closure)
            cols["silence"].append(e.silence)
            cols["f1"].append(e.f1)
            cols["f2"].append(e.f2)
            cols["rel"].append(e.power_db - e.level_db)
            cols["bands"].append(np.asarray(e.bands, dtype=np.float64))
            kinds.append("silence" if idx[j] < 0 else u.phones[int(idx[j])].cls.kind)
            labels.append("" if idx[j] < 0 else u.phones[int(idx[j])].cls.canonical)
            events.append(int(ev[j]))
    out = {k: np.array(v) for k, v in cols.items()}
    out["kind"] = np.array(kinds)
    out["label"] = np.array(labels)
    out["event"] = np.array(events)
    return out


def _shift(a: FloatArray, k: int, utt: npt.NDArray[np.int64]) -> FloatArray:
    """``a[t - k]`` within the same utterance (its edge frame outside it)."""
    idx = np.clip(np.arange(len(a)) - k, 0, len(a) - 1)
    out = a[idx].copy()
    bad = utt[idx] != utt
    out[bad] = a[bad]
    return out


def _band_sums(d: dict[str, npt.NDArray[np.generic]]) -> dict[str, FloatArray]:
    from lipstream.core.formants import band_edges

    centre = band_edges()[1:-1]  # each band's peak frequency
    b = np.asarray(d["bands"], dtype=np.float64)

    def band(lo: float, hi: float) -> FloatArray:
        return np.log10(np.sum(10.0 ** b[:, (centre >= lo) & (centre < hi)], axis=1))

    return {
        "low": band(0, 500),
        "mid": band(500, 2000),
        "high": band(1000, 1e9),
        "top": band(3000, 1e9),
    }


def _place_cues(d: dict[str, npt.NDArray[np.generic]]) -> FloatArray:
    u = np.asarray(d["utt"], dtype=np.int64)
    bs = _band_sums(d)
    cols = []
    logs = []
    for name in ("f1", "f2"):
        v = np.asarray(d[name], dtype=np.float64)
        logs.append(np.log(np.where(np.isfinite(v) & (v > 0), v, np.nan)))
    balance = (bs["high"] - bs["low"], bs["mid"] - bs["low"], bs["top"] - bs["low"])
    for k in (3, 2, 1, 0, -1):  # frames t-3 .. t+1: what the look-ahead allows
        for lf in logs:
            s = _shift(lf, k, u)
            cols += [np.nan_to_num(s - np.nanmean(lf)), np.isfinite(s).astype(np.float64)]
        cols += [_shift(a, k, u) for a in (*balance, np.asarray(d["rel"], np.float64))]
    return np.nan_to_num(np.column_stack(cols))


def _candidates(d: dict[str, npt.NDArray[np.generic]]) -> npt.NDArray[np.bool_]:
    kind = d["kind"]
    speech = (kind != "silence") & (kind != "noise")
    return speech & (d["closure"].astype(bool) | (d["key"] == 0))


def closures() -> None:
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import roc_auc_score

    from training.speech import load_training

    sets = {
        "festival/flite": _frames(
            [u for u in load_training(families=list(FESTIVAL_FLITE)) if u.source != "natural"]
        ),
        "natural": _frames(load_corpus("natural")),
        "synthetic": _frames(load_corpus("synthetic")),
    }
    x = {k: _place_cues(d) for k, d in sets.items()}
    m = _candidates(sets["festival/flite"])
    y = sets["festival/flite"]["kind"][m] == "bilabial"
    mu, sd = x["festival/flite"][m].mean(0), x["festival/flite"][m].std(0) + 1e-6
    clf = LogisticRegression(C=0.3, max_iter=2000, class_weight="balanced")
    clf.fit((x["festival/flite"][m] - mu) / sd, y)
    print("| frames (bilabial / all closed or flagged) | trained on | scored on | ROC AUC |")
    print("|---|---|---|---|")
    for name, d in sets.items():
        mt = _candidates(d)
        yt = d["kind"][mt] == "bilabial"
        p = clf.predict_proba((x[name][mt] - mu) / sd)[:, 1]
        auc = roc_auc_score(yt, p)
        print(f"| {int(yt.sum())} / {int(mt.sum())} | festival/flite | {name} | {auc:.3f} |")
    print()
    print("| speech | labial dip D (dB) | closure recall % | wrongly closed % |")
    print("|---|---|---|---|")
    for name, d in sets.items():
        u = np.asarray(d["utt"], dtype=np.int64)
        high = 10.0 * _band_sums(d)["high"]
        peak = np.max(np.stack([_shift(high, k, u) for k in range(7)]), axis=0)
        local_min = (high <= _shift(high, 1, u)) & (high <= _shift(high, -1, u))
        kind, ev, key = d["kind"], d["event"], d["key"]
        speech = (kind != "silence") & (kind != "noise")
        wrong_base = speech & (kind != "bilabial")
        for dip in (None, 10.0, 15.0, 20.0):
            closed = key == 0
            if dip is not None:
                closed = closed | ((peak - high >= dip) & local_min & ~d["silence"].astype(bool))
            events = set(ev[ev >= 0].tolist())
            hit = set(ev[(ev >= 0) & closed].tolist())
            label = "none (today)" if dip is None else f"{dip:.0f}"
            print(
                f"| {name} | {label} | {100 * len(hit) / len(events):.1f} |"
                f" {100 * closed[wrong_base].mean():.1f} |"
            )
    print()
    print("| speech | wrongly closed frames today | the phones they are in (most frequent) |")
    print("|---|---|---|")
    for name, d in sets.items():
        kind = d["kind"]
        wrong = (kind != "silence") & (kind != "noise") & (kind != "bilabial") & (d["key"] == 0)
        top = Counter(d["label"][wrong].tolist()).most_common(6)
        print(f"| {name} | {int(wrong.sum())} | " + ", ".join(f"{p} {k}" for p, k in top) + " |")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("what", choices=("within", "closures"))
    ap.add_argument("--families", default="flite-cg,festival-hts,festival-diphone,objteach-ja")
    args = ap.parse_args(argv)
    if args.what == "within":
        print("| family | utterances | trained on its own other utterances % | voice held out % |")
        print("|---|---|---|---|")
        within(args.families.split(","))
    else:
        closures()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
