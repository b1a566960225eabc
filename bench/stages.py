"""Per-frame stages, compiled against the Python they replaced: µs per output frame.

    python -m bench.stages [--base REV] [--seconds 60] [--repeats 7]
                           [--out bench/out/stages.json]

The stages of a base revision (default: where this branch left main) are loaded from git
(``git show REV:service/lipstream/core/...``) next to today's, and both are timed in the
same process, interleaved (old, new, old, new, ...), on the same inputs: 16 kHz natural
corpus recordings (``bench.cost.long_audio``) in 100 ms and 20 ms chunks, default
:class:`~lipstream.core.session.Session` settings (24 fps, streaming, ``keys="levels"``,
the default look-ahead).  The machine is shared, so the ratios old / new of one run are
the result; the absolute figures move with the load.

* ``EltStage.push``: the tracker's output of each chunk in, the ELT frames out.
* ``LimitedFilter``: the ELT frames of each chunk in (old: ``push`` per frame; new:
  ``push_many`` with ``EltStage.fields``, as the Session calls it), the decided frames
  out, then ``flush``.
* sets: the output-set fields of each push's frames, and of 8 and 100 frames per call
  (old: ``sets.frame_fields`` per frame; new: ``sets.frame_fields_many``, which the
  Session now takes for every push).
* ``Session.push``, all outputs: a whole stream (decode to frames with every output
  set), old = today's Session with the base revision's EltStage and LimitedFilter put in
  (the sets are today's in both).
* D11 (the lip closure heard): the ELT frames of each chunk in, their probabilities out;
  old: ``labial.LabialStage``, the plain-Python specification (``push``, then
  ``probabilities`` up to the last frame), new: ``labial.CompiledLabialStage`` (both today's
  code: the same bits, ``tests/core/test_labial.py``).

Timer: ``time.perf_counter_ns`` around the stage calls only, median over repeats.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from bench.cost import SR, chunks, long_audio, machine
from lipstream.core import formants, kernels, labial, lipheight, sets, streaming, warm
from lipstream.core.lipheight import EltFrame
from lipstream.core.session import Session, SessionConfig, output_frames
from training.corpus import REPO_ROOT


def base_rev() -> str:
    out = subprocess.run(
        ["git", "-C", str(REPO_ROOT), "merge-base", "HEAD", "main"],
        capture_output=True,
        text=True,
        check=True,
    )
    return out.stdout.strip()


def old_module(rev: str, name: str, env: dict[str, object] | None = None) -> ModuleType:
    """``lipstream/core/<name>.py`` at ``rev``, as a module of its own; its imports of the
    names in ``env`` (``from lipstream.core import <name>``) taken from ``env``."""
    src = subprocess.run(
        ["git", "-C", str(REPO_ROOT), "show", f"{rev}:service/lipstream/core/{name}.py"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    for dep in env or {}:
        src = src.replace(f"from lipstream.core import {dep}\n", "")
    spec = importlib.util.spec_from_loader(f"old_{name}", loader=None)
    assert spec is not None
    mod = importlib.util.module_from_spec(spec)
    mod.__dict__.update(env or {})
    sys.modules[spec.name] = mod  # (dataclasses look their module up)
    exec(compile(src, f"{rev[:8]}:{name}.py", "exec"), mod.__dict__)
    return mod


def old_filter_class(old_streaming: ModuleType) -> type:
    """The base revision's LimitedFilter, with ``push_many`` as a loop over ``push``
    (what today's Session calls)."""

    class Old(old_streaming.LimitedFilter):  # type: ignore[misc, name-defined]
        def push_many(
            self, frames: Sequence[EltFrame], fields: object = None, bands: object = None
        ) -> list[tuple[EltFrame, int, float]]:
            return [d for f in frames for d in self.push(f)]

    return Old


def old_elt_class(old_lipheight: ModuleType) -> type:
    """The base revision's EltStage, with empty ``fields`` and ``bands`` (today's Session
    passes them on to the filter, which then reads the frames)."""

    class Old(old_lipheight.EltStage):  # type: ignore[misc, name-defined]
        fields = np.zeros((0, kernels.ELT_FIELDS))
        bands = np.zeros((0, 0), np.float32)

    return Old


def tracker_pushes(pcm: bytes, chunk_ms: int) -> list[tuple[Any, Any, int | None]]:
    """(TrackOut, FrameFeatures, final_total) of each chunk, then of the flush."""
    s = Session(SessionConfig(sample_rate=SR))
    p = s.params
    out = []
    for part in chunks(pcm, chunk_ms):
        w = s.frame_audio(part)
        f = formants.analyse(w, SR, p.lpc_cutoff_hz, p.lpc_order)
        out.append((s.tracker.push(f), f, None))
    f = formants.analyse(s.framer.flush(), SR, p.lpc_cutoff_hz, p.lpc_order)
    out.append((s.tracker.push(f), f, output_frames(s.framer.total, SR, p.fps)))
    return out


def time_elt(cls: type, pushes: Sequence[tuple[Any, Any, int | None]]) -> tuple[int, int]:
    p = Session(SessionConfig(sample_rate=SR)).params
    st = cls(p)
    ns = n = 0
    for tr, f, final in pushes:
        t = time.perf_counter_ns()
        got = st.push(tr, f, final_total=final)
        ns += time.perf_counter_ns() - t
        n += len(got)
    return ns, n


def time_filter(cls: type, parts: Sequence[tuple[list[EltFrame], Any]]) -> tuple[int, int]:
    s = Session(SessionConfig(sample_rate=SR))
    filt = cls(s.params, s.filter.L)
    ns = n = 0
    for part, fields in parts:
        t = time.perf_counter_ns()
        got = filt.push_many(part, fields)
        ns += time.perf_counter_ns() - t
        n += len(got)
    t = time.perf_counter_ns()
    n += len(filt.flush())
    return ns + time.perf_counter_ns() - t, n


def time_session(
    parts: Sequence[bytes], elt_cls: type | None, filt_cls: type | None
) -> tuple[int, int]:
    s = Session(SessionConfig(sample_rate=SR))
    if elt_cls is not None:
        s.elt = elt_cls(s.params)
    if filt_cls is not None:
        s.filter = filt_cls(s.params, s.filter.L)
    t = time.perf_counter_ns()
    n = sum(len(s.push(p)) for p in parts) + len(s.flush())
    return time.perf_counter_ns() - t, n


def session_pushes(parts: Sequence[bytes]) -> list[list[tuple[str | None, int, float]]]:
    """(viseme, key, lip height) of the frames of each push of a default Session."""
    s = Session(SessionConfig(sample_rate=SR))
    out = [s.push(p) for p in parts] + [s.flush()]
    return [[(f.extra.get("viseme"), f.key, f.lip_height) for f in fr] for fr in out]


def time_sets(
    many: bool, pushes: Sequence[Sequence[tuple[str | None, int, float]]]
) -> tuple[int, int]:
    outputs = sets.DEFAULT_OUTPUTS - sets.FRAME_OUTPUTS
    ns = n = 0
    for items in pushes:
        t = time.perf_counter_ns()
        if many:
            got = sets.frame_fields_many(items, outputs)
        else:
            got = [sets.frame_fields(v, k, h, outputs) for v, k, h in items]
        ns += time.perf_counter_ns() - t
        n += len(got)
    return ns, n


def labial_pushes(parts: Sequence[tuple[list[EltFrame], Any]]) -> list[tuple[Any, Any]]:
    """The fields and bands (float64) of each push's ELT frames, as the D11 stage takes them."""
    return [
        (fields, np.array([f.bands for f in part], np.float64).reshape(len(part), -1))
        for part, fields in parts
        if part
    ]


def time_labial(compiled: bool, pushes: Sequence[tuple[Any, Any]]) -> tuple[int, int]:
    model = labial.default_model()
    s = Session(SessionConfig(sample_rate=SR))
    la, fps = s.filter.L, s.params.fps
    ns = n = 0
    if compiled:
        fast = labial.CompiledLabialStage(model, la, fps)
        for fields, bands in pushes:
            t = time.perf_counter_ns()
            n += len(fast.push(fields, bands))
            ns += time.perf_counter_ns() - t
        t = time.perf_counter_ns()
        n += len(fast.flush())
        return ns + time.perf_counter_ns() - t, n
    plain = labial.LabialStage(model, la, fps)
    for fields, bands in pushes:
        t = time.perf_counter_ns()
        plain.push(fields, bands)
        n += len(plain.probabilities(plain.next + len(fields), final=False))
        ns += time.perf_counter_ns() - t
    t = time.perf_counter_ns()
    n += len(plain.probabilities(plain.next + 1, final=True))
    return ns + time.perf_counter_ns() - t, n


def compare(
    label: str, old: Callable[[], tuple[int, int]], new: Callable[[], tuple[int, int]], reps: int
) -> dict[str, Any]:
    old(), new()  # warm-up
    t_old, t_new = [], []
    for _ in range(reps):
        ns, n_old = old()
        t_old.append(ns)
        ns, n_new = new()
        t_new.append(ns)
    assert n_old == n_new, (label, n_old, n_new)
    o = statistics.median(t_old) / 1000.0 / n_new
    w = statistics.median(t_new) / 1000.0 / n_new
    row = {"stage": label, "frames": n_new, "old_us": o, "new_us": w, "ratio": o / w}
    print(f"{label:40s} {o:8.2f} → {w:8.2f} µs/frame  (× {o / w:.2f})", file=sys.stderr)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--base", default=None, help="revision to compare with (default: merge-base)")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", type=Path, default=REPO_ROOT / "bench" / "out" / "stages.json")
    args = ap.parse_args(argv)
    rev = args.base or base_rev()
    warm.warm_up()
    old_elt = old_elt_class(old_module(rev, "lipheight"))
    old_filter = old_filter_class(old_module(rev, "streaming"))
    pcm = long_audio(args.seconds).tobytes()
    seconds = len(pcm) / 2 / SR
    cases: list[tuple[str, Callable[[], tuple[int, int]], Callable[[], tuple[int, int]]]] = []
    decided: list[list[tuple[str | None, int, float]]] = []
    for ms in (100, 20):
        pushes = tracker_pushes(pcm, ms)
        elt = lipheight.EltStage(Session(SessionConfig(sample_rate=SR)).params)
        parts = [(elt.push(tr, f, final_total=final), elt.fields) for tr, f, final in pushes]
        audio = chunks(pcm, ms)
        decided = session_pushes(audio)
        cases += [
            (
                f"EltStage.push, {ms} ms chunks",
                partial(time_elt, old_elt, pushes),
                partial(time_elt, lipheight.EltStage, pushes),
            ),
            (
                f"LimitedFilter (levels), {ms} ms chunks",
                partial(time_filter, old_filter, parts),
                partial(time_filter, streaming.LimitedFilter, parts),
            ),
            (
                f"sets (frame_fields), {ms} ms chunks",
                partial(time_sets, False, decided),
                partial(time_sets, True, decided),
            ),
            (
                f"Session.push all outputs, {ms} ms chunks",
                partial(time_session, audio, old_elt, old_filter),
                partial(time_session, audio, None, None),
            ),
            (
                f"D11 labial (Python → compiled), {ms} ms chunks",
                partial(time_labial, False, labial_pushes(parts)),
                partial(time_labial, True, labial_pushes(parts)),
            ),
        ]
    # the sets over many frames per call (a whole file, or many sessions' frames at once)
    flat = [x for push in decided for x in push]
    for size in (8, 100):
        batches = [flat[i : i + size] for i in range(0, len(flat), size)]
        cases.append(
            (
                f"sets (frame_fields), {size} frames per call",
                partial(time_sets, False, batches),
                partial(time_sets, True, batches),
            )
        )
    rows = [compare(label, old, new, args.repeats) for label, old, new in cases]
    for r in rows:
        r["fps"] = 24
        r["ms_per_audio_s_old"] = r["old_us"] * r["frames"] / 1000.0 / seconds
        r["ms_per_audio_s_new"] = r["new_us"] * r["frames"] / 1000.0 / seconds
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps({"machine": machine(), "base": rev, "seconds": seconds, "rows": rows}, indent=1)
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
