"""Lip closures heard in the audio (D11): train the packaged model.

    python -m training.closures [--out PATH]   # rebuilds service/lipstream/data/labial_model.json

The model (:mod:`lipstream.core.labial`) is a logistic regression over each frame's cues,
fitted on every speech frame of the training speech (`training.speech.load_training`:
espeak-ng, festival and flite voices with exact phone times, and the natural recordings;
MBROLA never) to tell frames inside p, b, m from all other speech frames, classes
balanced.  Its two thresholds are fixed here (:data:`ON`, :data:`REOPEN`), chosen on the
festival/flite/espeak training voices before any held-out figure was made.  The cues are
the engine's own (`training.engine`: the Session's ELT frames, D11 off).

`bench.closures` gives its held-out figures: each fold a model fitted here on the rest.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from lipstream.core import kernels, labial
from lipstream.core.lipheight import elt_fields
from lipstream.core.params import DEFAULT_FPS, lookahead_reach, make_params
from training.corpus import REPO_ROOT, Utterance, phone_index
from training.engine import run_engine

FloatArray = npt.NDArray[np.float64]
MODEL_PATH = REPO_ROOT / "service" / "lipstream" / "data" / "labial_model.json"
#: In a run of frames at least this likely, the first with at least LOW_MIN of its energy
#: below 400 Hz (and its height below the open level: kernels.level_keys) closes;
#: a D4 closure less likely than REOPEN stays open.  Chosen on the festival/flite/espeak
#: families held out in turn, before the natural speakers' figures were made (and kept when
#: the rule went from a run's first frame to its first frame low in energy and not open).
ON = 0.6
REOPEN = 0.3
LOW_MIN = 0.7
#: LogisticRegression's inverse regularisation.
C = 0.3
FPS = DEFAULT_FPS


def utterance_rows(u: Utterance) -> dict[str, npt.NDArray[Any]]:
    """One utterance's ELT fields and bands, its frames' silence flags, which frames are
    inside p/b/m (``y``) and which are speech."""
    x, sr = u.read()
    efs = [f.ef for f in run_engine(x, sr, labial_closure=False)]
    fields = elt_fields(efs)
    bands = np.array([e.bands for e in efs], np.float64)
    idx = phone_index(u.phones, np.arange(len(efs)) / FPS)
    kind = np.array(["silence" if i < 0 else u.phones[int(i)].cls.kind for i in idx])
    silence = fields[:, kernels.E_SILENCE] != 0.0
    speech = (kind != "silence") & (kind != "noise") & ~silence
    return {
        "fields": fields,
        "bands": bands,
        "silence": silence,
        "y": kind == "bilabial",
        "speech": speech,
    }


def row_mean(parts: Sequence[dict[str, npt.NDArray[Any]]]) -> FloatArray:
    """The mean per-frame cues (before normalisation) over the speech frames (not flagged
    silence) of `parts`: where a stream's running mean starts."""
    rows = [
        row[: labial.N_NORM]
        for p in parts
        for f, b, sil in zip(p["fields"].tolist(), p["bands"].tolist(), p["silence"], strict=True)
        if not sil and (row := labial.frame_row(f, b)) is not None
    ]
    arr = np.array(rows)
    arr = arr[np.isfinite(arr).all(axis=1)]
    out: FloatArray = arr.mean(axis=0)
    return out


def features(part: dict[str, npt.NDArray[Any]], mean: FloatArray) -> FloatArray:
    """The features the engine's LabialStage computes for one utterance (default
    look-ahead, 24 fps), its running mean starting at `mean`."""
    reach = lookahead_reach(max(labial.OFFSETS), make_params().lookahead)  # LabialStage's
    return labial.utterance_features(part["fields"], part["bands"], mean, reach, FPS)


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


def cmd_train(out: Path = MODEL_PATH) -> int:
    from training.speech import load_training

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
        "command": "python -m training.closures",
    }
    out.write_text(json.dumps(model.to_json(meta), indent=1) + "\n", encoding="utf-8")
    print(f"written {out} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=MODEL_PATH, help="model JSON (default: packaged)")
    args = ap.parse_args(argv)
    return cmd_train(args.out)


if __name__ == "__main__":
    raise SystemExit(main())
