"""Formant accuracy against Praat: our F1/F2 (LPC on a band-limited spectrum) vs Burg.

    python -m bench.formants [--subset all|synthetic|natural] [--out bench/out/formants.json]

Truth
    Praat via praat-parselmouth: ``Sound.to_formant_burg(time_step=0.01,
    max_number_of_formants=5, maximum_formant=CEILING, window_length=0.025,
    pre_emphasis_from=50)`` on the file's own samples and rate.  CEILING is 5000 Hz for
    male and 5500 Hz for female voices (Praat's manual); for voices of unknown gender
    (most natural files) it is chosen from Praat's pitch: median voiced F0 < 165 Hz →
    5000, else 5500 (the chosen ceiling is in the JSON output per utterance).

Frames
    Our analysis frame j is centred on sample ``c_j = (j * sr) // 100``
    (``lipstream.core.pcm.frame_centre``), time ``t_j = c_j / sr``.  Praat values are
    read at ``t_j`` with ``Formant.get_value_at_time(n, t_j)`` / ``Pitch.get_value_at_time``
    (linear interpolation between Praat's frames; undefined next to undefined frames).
    A frame is *evaluated* when
      1. ``t_j`` lies in a phone of kind ``vowel`` (training/phones.py classes: espeak
         events for synthetic speech, forced alignments for natural): start ≤ t_j < end;
      2. Praat's pitch (``Sound.to_pitch()``, defaults: 10 ms step at 75 Hz floor,
         600 Hz ceiling) is defined at t_j (voiced);
      3. Praat's F1 and F2 are both defined at t_j.
    Consonants, pauses and unvoiced vowel edges are therefore excluded.

Error
    Relative error ``|ours − praat| / praat`` per formant, median over evaluated frames.
    A frame where *our* F1 or F2 is undefined (NaN: fewer than two resonances pass the
    bandwidth test) is not in the median; its share is reported as ``miss%``.

Our side
    ``lipstream.core.formants.analyse(windows, sr, cutoff, order)`` on the windows of
    ``lipstream.core.pcm.Framer`` (the code the Session runs), for LPC order ×
    cut-off (internal rate = 2 × cut-off; a cut-off at or above Nyquist means full band).
    Only evaluated rows are analysed (rows are independent, see formants.py).
    Extra reference runs: the paper's literal setting (order 64 at the full input rate)
    on the 48 kHz natural files, and order 18 full band on the 16 kHz natural files.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from lipstream.core.formants import analyse
from lipstream.core.params import Params
from lipstream.core.pcm import Framer, frame_centre
from training.corpus import REPO_ROOT, SUBSETS, Utterance, load_corpus

FloatArray = npt.NDArray[np.float64]

ORDERS = (8, 10, 12, 14, 16, 18)
CUTOFFS = (4000.0, 5000.0, 5500.0, 8000.0)
DEFAULT = (Params().lpc_order, Params().lpc_cutoff_hz)
CEILING_HZ = {"male": 5000.0, "female": 5500.0}
#: unknown gender: Praat ceiling from the median voiced Praat F0 (Hz)
GENDER_F0_SPLIT_HZ = 165.0
PRAAT_BURG: dict[str, float] = {
    "time_step": 0.01,
    "max_number_of_formants": 5,
    "window_length": 0.025,
    "pre_emphasis_from": 50.0,
}


@dataclass
class Evaluated:
    """The evaluated frames of one utterance: Praat truth and our windows."""

    sample_rate: int
    frames: npt.NDArray[np.int64]  # analysis frame indices j
    praat_f1: FloatArray
    praat_f2: FloatArray
    windows: FloatArray  # (n, win + 1) rows of Framer output for those frames
    ceiling: float
    n_vowel_frames: int  # frames in vowels before the voicing / Praat-defined tests
    meta: dict[str, Any] = field(default_factory=dict)


def frame_windows(x: FloatArray, sr: int) -> FloatArray:
    """All analysis windows of a whole signal, exactly as a Session cuts them."""
    fr = Framer(sr)
    return np.concatenate([fr.push(x), fr.flush()])


def praat_truth(
    x: FloatArray, sr: int, times: FloatArray, gender: str
) -> tuple[FloatArray, FloatArray, FloatArray, float]:
    """Praat F0, F1, F2 (Hz, NaN where undefined) at ``times`` and the ceiling used."""
    import parselmouth

    snd = parselmouth.Sound(x, sampling_frequency=float(sr))
    pitch = snd.to_pitch()
    f0 = np.array([pitch.get_value_at_time(float(t)) for t in times], dtype=float)
    ceiling = CEILING_HZ.get(gender)
    if ceiling is None:
        voiced = pitch.selected_array["frequency"]
        voiced = voiced[voiced > 0]
        med = float(np.median(voiced)) if voiced.size else GENDER_F0_SPLIT_HZ
        ceiling = CEILING_HZ["male"] if med < GENDER_F0_SPLIT_HZ else CEILING_HZ["female"]
    fm = snd.to_formant_burg(maximum_formant=ceiling, **PRAAT_BURG)
    f1 = np.array([fm.get_value_at_time(1, float(t)) for t in times], dtype=float)
    f2 = np.array([fm.get_value_at_time(2, float(t)) for t in times], dtype=float)
    return f0, f1, f2, ceiling


def evaluate_signal(
    x: FloatArray, sr: int, vowels: Iterable[tuple[float, float]], gender: str
) -> Evaluated:
    """Pick the evaluated frames of a signal (see the module docstring)."""
    windows = frame_windows(x, sr)
    n = windows.shape[0]
    t = np.array([frame_centre(j, sr) for j in range(n)], dtype=float) / sr
    in_vowel = np.zeros(n, dtype=bool)
    for a, b in vowels:
        in_vowel |= (t >= a) & (t < b)
    f0, f1, f2, ceiling = praat_truth(x, sr, t, gender)
    ok = in_vowel & np.isfinite(f0) & np.isfinite(f1) & np.isfinite(f2)
    idx = np.flatnonzero(ok)
    return Evaluated(sr, idx, f1[idx], f2[idx], windows[idx], ceiling, int(in_vowel.sum()))


def evaluate_utterance(u: Utterance) -> Evaluated:
    x, sr = u.read()
    vowels = [(p.start, p.end) for p in u.phones if p.cls.kind == "vowel"]
    ev = evaluate_signal(x, sr, vowels, u.gender)
    ev.meta = {"id": u.id, "language": u.language, "gender": u.gender, "source": u.source}
    return ev


def ours(ev: Evaluated, cutoff: float, order: int) -> tuple[FloatArray, FloatArray]:
    """Our F1, F2 on the evaluated frames (cut-off clamped to Nyquist, as params.py does)."""
    c = min(cutoff, ev.sample_rate / 2)
    f = analyse(ev.windows, ev.sample_rate, c, order)
    return f.f1, f.f2


def rel_errors(ev: Evaluated, cutoff: float, order: int) -> tuple[FloatArray, FloatArray]:
    """Per-frame relative errors of F1 and F2 (NaN where ours is undefined)."""
    f1, f2 = ours(ev, cutoff, order)
    return np.abs(f1 - ev.praat_f1) / ev.praat_f1, np.abs(f2 - ev.praat_f2) / ev.praat_f2


def summarise(e1: FloatArray, e2: FloatArray) -> dict[str, float]:
    """Median relative errors (finite frames only) and the share of frames we miss."""
    n = int(e1.size)
    both = np.isfinite(e1) & np.isfinite(e2)
    if n == 0 or not both.any():
        return {"n": n, "f1": float("nan"), "f2": float("nan"), "miss": float("nan")}
    return {
        "n": n,
        "f1": float(np.median(e1[both])),
        "f2": float(np.median(e2[both])),
        "miss": float(1.0 - both.mean()),
    }


Cell = tuple[str, str, str]  # (source, language, gender)


def cells_of(meta: dict[str, Any]) -> list[Cell]:
    s, lang, g = meta["source"], meta["language"], meta["gender"]
    return [(s, lang, g), (s, lang, "*"), (s, "*", "*"), ("*", "*", "*")]


def grouped(
    evs: Sequence[Evaluated], errs: Sequence[tuple[FloatArray, FloatArray]]
) -> dict[Cell, dict[str, float]]:
    acc: dict[Cell, tuple[list[FloatArray], list[FloatArray]]] = {}
    for ev, (e1, e2) in zip(evs, errs, strict=True):
        for c in cells_of(ev.meta):
            a1, a2 = acc.setdefault(c, ([], []))
            a1.append(e1)
            a2.append(e2)
    return {c: summarise(np.concatenate(a1), np.concatenate(a2)) for c, (a1, a2) in acc.items()}


def macro(res: dict[Cell, dict[str, float]]) -> float:
    """Mean over the source × language × gender cells of (median F1 + median F2) / 2."""
    leaf = [v for c, v in res.items() if "*" not in c and v["n"] > 0]
    return float(np.mean([(v["f1"] + v["f2"]) / 2 for v in leaf]))


def _pct(v: float) -> str:
    return "-" if not np.isfinite(v) else f"{100 * v:.1f}"


def cell_sort_key(c: Cell) -> tuple[str, ...]:
    return tuple("~" if x == "*" else x for x in c)


def run(subset: str, out: Path | None, log: bool = True) -> dict[str, Any]:
    t0 = time.perf_counter()
    utts = load_corpus(subset)
    evs = [evaluate_utterance(u) for u in utts]
    t_praat = time.perf_counter() - t0
    grid: dict[tuple[int, float], dict[Cell, dict[str, float]]] = {}
    for order in ORDERS:
        for cutoff in CUTOFFS:
            errs = [rel_errors(ev, cutoff, order) for ev in evs]
            grid[(order, cutoff)] = grouped(evs, errs)
            if log:
                a = grid[(order, cutoff)][("*", "*", "*")]
                print(
                    f"order {order:2d} cutoff {cutoff:6.0f}: "
                    f"F1 {_pct(a['f1'])} % F2 {_pct(a['f2'])} %",
                    file=sys.stderr,
                )

    # Reference settings, each next to the default on the same frames.
    extras: dict[str, dict[str, Any]] = {}

    def extra(
        name: str, sel: list[Evaluated], settings: list[tuple[str, float | None, int]]
    ) -> None:
        if not sel:
            return
        row: dict[str, Any] = {"files": [e.meta["id"] for e in sel]}
        for label, cutoff, order in settings:
            errs = [
                rel_errors(e, cutoff if cutoff is not None else e.sample_rate / 2, order)
                for e in sel
            ]
            row[label] = summarise(
                np.concatenate([a for a, _ in errs]), np.concatenate([b for _, b in errs])
            )
        extras[name] = row

    nat = [e for e in evs if e.meta["source"] == "natural"]
    dflt = (f"default {DEFAULT[0]} @ {2 * DEFAULT[1] / 1000:g} kHz", DEFAULT[1], DEFAULT[0])
    extra(
        "48 kHz natural: paper's order 64 full band",
        [e for e in nat if e.sample_rate >= 44100],
        [("order 64 @ 48 kHz (paper)", None, 64), ("order 18 @ 16 kHz", 8000.0, 18), dflt],
    )
    extra(
        "16 kHz natural: order 18 full band",
        [e for e in nat if e.sample_rate == 16000],
        [("order 18 @ 16 kHz (full band)", None, 18), dflt],
    )
    result = {
        "praat": {
            **PRAAT_BURG,
            "ceiling_hz": CEILING_HZ,
            "unknown_gender_f0_split_hz": GENDER_F0_SPLIT_HZ,
        },
        "default": {"order": DEFAULT[0], "cutoff_hz": DEFAULT[1]},
        "utterances": [
            {
                **e.meta,
                "sample_rate": e.sample_rate,
                "ceiling_hz": e.ceiling,
                "vowel_frames": e.n_vowel_frames,
                "evaluated_frames": int(e.frames.size),
            }
            for e in evs
        ],
        "grid": [
            {
                "order": o,
                "cutoff_hz": c,
                "cells": [
                    {"cell": list(k), **v}
                    for k, v in sorted(r.items(), key=lambda kv: cell_sort_key(kv[0]))
                ],
            }
            for (o, c), r in grid.items()
        ],
        "extras": extras,
        "seconds_praat": round(t_praat, 1),
        "seconds_total": round(time.perf_counter() - t0, 1),
    }
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=1), encoding="utf-8")
    print(markdown(grid, extras, evs))
    return result


def markdown(
    grid: dict[tuple[int, float], dict[Cell, dict[str, float]]],
    extras: dict[str, dict[str, Any]],
    evs: Sequence[Evaluated],
) -> str:
    lines: list[str] = []
    total = grid[DEFAULT][("*", "*", "*")]
    n_vowel = sum(e.n_vowel_frames for e in evs)
    lines.append(
        f"Evaluated frames: {total['n']} of {n_vowel} frames centred in vowels "
        f"({len(evs)} utterances)."
    )
    lines.append("")
    lines.append(f"### Per cell at the default (order {DEFAULT[0]}, cut-off {DEFAULT[1]:.0f} Hz)")
    lines.append("")
    lines.append("median relative error %, miss% = frames where ours has no F1/F2")
    lines.append("")
    best = min(grid, key=lambda k: macro(grid[k]))
    lines.append(
        "| source | lang | gender | frames | F1 % | F2 % | miss % "
        f"| F1 % (best: {best[0]} @ {best[1]:.0f}) | F2 % (best) |"
    )
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for c in sorted(grid[DEFAULT], key=cell_sort_key):
        v, b = grid[DEFAULT][c], grid[best][c]
        lines.append(
            f"| {c[0]} | {c[1]} | {c[2]} | {v['n']} | {_pct(v['f1'])} | {_pct(v['f2'])} | "
            f"{_pct(v['miss'])} | {_pct(b['f1'])} | {_pct(b['f2'])} |"
        )
    lines.append("")
    lines.append("### LPC order × cut-off (internal rate = 2 × cut-off)")
    lines.append("")
    lines.append(
        "all/syn/nat: pooled median relative error % F1 / F2; macro = mean over the "
        "source × language × gender cells of (F1 + F2)/2 %; miss % over all frames."
    )
    lines.append("")
    lines.append(
        "| order | cut-off Hz | all F1 | all F2 | syn F1 | syn F2 | nat F1 | nat F2 "
        "| macro | miss % |"
    )
    lines.append("|---|---|---|---|---|---|---|---|---|---|")

    def sf(d: dict[str, float] | None, k: str) -> str:
        return _pct(d[k]) if d else "-"

    for (o, cut), r in sorted(grid.items(), key=lambda kv: macro(kv[1])):
        a, s, n = r[("*", "*", "*")], r.get(("synthetic", "*", "*")), r.get(("natural", "*", "*"))
        mark = " (default)" if (o, cut) == DEFAULT else ""
        lines.append(
            f"| {o}{mark} | {cut:.0f} | {_pct(a['f1'])} | {_pct(a['f2'])} | "
            f"{sf(s, 'f1')} | {sf(s, 'f2')} | "
            f"{sf(n, 'f1')} | {sf(n, 'f2')} | {100 * macro(r):.1f} | {_pct(a['miss'])} |"
        )
    if extras:
        lines.append("")
        lines.append("### Reference settings (same frames as the default beside them)")
        lines.append("")
        lines.append("| files | setting | frames | F1 % | F2 % | miss % |")
        lines.append("|---|---|---|---|---|---|")
        for name, row in extras.items():
            for label, v in row.items():
                if label == "files":
                    continue
                lines.append(
                    f"| {name} | {label} | {v['n']} | "
                    f"{_pct(v['f1'])} | {_pct(v['f2'])} | {_pct(v['miss'])} |"
                )
    return "\n".join(lines)


# --- known truth: synthetic vowels --------------------------------------------------------

#: (F1, F2, F3) Hz of cardinal-ish vowels (Peterson & Barney adult averages, rounded)
KNOWN_VOWELS: dict[str, tuple[float, float, float]] = {
    "i": (280.0, 2250.0, 2900.0),
    "e": (450.0, 1950.0, 2600.0),
    "a": (750.0, 1250.0, 2550.0),
    "o": (500.0, 900.0, 2450.0),
    "u": (320.0, 900.0, 2300.0),
    "ae": (650.0, 1750.0, 2500.0),
}
KNOWN_VOICES: dict[str, float] = {"male": 120.0, "female": 220.0}  # F0 Hz
BANDWIDTHS_HZ = (80.0, 100.0, 150.0, 200.0, 250.0)


def synth_vowel(
    formants_hz: Sequence[float], f0: float, sr: int, seconds: float = 0.5, seed: int = 0
) -> FloatArray:
    """A steady vowel: glottal pulses (with 0.5 % jitter) through a cascade of two-pole
    resonators at ``formants_hz`` (+ 3.5 and 4.5 kHz if below Nyquist), −12 dB peak."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(seed)
    n = round(seconds * sr)
    src = np.zeros(n)
    t = 0.0
    while t < n:
        src[int(t)] = 1.0
        t += sr / f0 * (1.0 + 0.005 * rng.standard_normal())
    # glottal roll-off: two poles at 0.97 (≈ −12 dB/octave)
    x = lfilter([1.0], [1.0, -1.94, 0.9409], src)
    extra = [f for f in (3500.0, 4500.0) if f < sr / 2 - 500]
    for k, f in enumerate([*formants_hz, *extra]):
        bw = BANDWIDTHS_HZ[min(k, len(BANDWIDTHS_HZ) - 1)]
        r = np.exp(-np.pi * bw / sr)
        a = [1.0, -2 * r * np.cos(2 * np.pi * f / sr), r * r]
        x = lfilter([sum(a)], a, x)
    x = x - x.mean()
    return np.asarray(0.25 * x / np.max(np.abs(x)))


def known_truth(
    rates: Sequence[int] = (16000, 22050), settings: Sequence[tuple[int, float]] | None = None
) -> dict[str, dict[str, float]]:
    """Median relative F1/F2 error against the *synthesis* formants, for Praat and for
    each (order, cut-off): a check that agreement with Praat is not agreement with
    Praat's own model order (Praat: 10 poles at 2 × ceiling)."""
    if settings is None:
        settings = [(o, c) for o in ORDERS for c in CUTOFFS]
    errs: dict[str, tuple[list[FloatArray], list[FloatArray]]] = {}
    for sr in rates:
        for gender, f0 in KNOWN_VOICES.items():
            for k, fs in enumerate(KNOWN_VOWELS.values()):
                x = synth_vowel(fs, f0, sr, seed=k)
                ev = evaluate_signal(x, sr, [(0.1, 0.4)], gender)
                tf1, tf2 = fs[0], fs[1]
                rows: list[tuple[str, FloatArray, FloatArray]] = [
                    ("praat", ev.praat_f1, ev.praat_f2)
                ]
                for o, c in settings:
                    f1, f2 = ours(ev, c, o)
                    rows.append((f"{o}@{c:.0f}", f1, f2))
                for key, f1, f2 in rows:
                    a1, a2 = errs.setdefault(key, ([], []))
                    a1.append(np.abs(f1 - tf1) / tf1)
                    a2.append(np.abs(f2 - tf2) / tf2)
    return {k: summarise(np.concatenate(a), np.concatenate(b)) for k, (a, b) in errs.items()}


def known_markdown(res: dict[str, dict[str, float]]) -> str:
    lines = [
        "| setting | frames | F1 % vs truth | F2 % vs truth | miss % |",
        "|---|---|---|---|---|",
    ]
    rest = sorted((k for k in res if k != "praat"), key=lambda k: res[k]["f1"] + res[k]["f2"])
    order = ["praat", *rest]
    for k in order:
        v = res[k]
        lines.append(f"| {k} | {v['n']} | {_pct(v['f1'])} | {_pct(v['f2'])} | {_pct(v['miss'])} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--subset", choices=SUBSETS, default="all")
    ap.add_argument("--out", type=Path, default=REPO_ROOT / "bench" / "out" / "formants.json")
    ap.add_argument("--no-known", action="store_true", help="skip the synthetic-vowel check")
    args = ap.parse_args(argv)
    result = run(args.subset, None)
    if not args.no_known:
        known = known_truth()
        result["known_truth"] = known
        print("\n### Known truth: synthetic vowels (6 vowels × F0 120/220 Hz × 16/22.05 kHz)\n")
        print(known_markdown(known))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
