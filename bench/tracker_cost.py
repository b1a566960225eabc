"""The tracker stage for many sessions a tick: one call for all of them against one call
per session, compiled against numpy; µs per session-frame.

    python -m bench.tracker_cost [--sessions 1 10 100 1000] [--frames 2 10]
                                 [--seconds 5] [--repeats 5] [--base REV]

Inputs: the features of 16 kHz natural corpus recordings (``bench.cost.long_audio``),
each session reading them from its own offset, ``--seconds`` of 100 Hz frames each;
every tick gives every session ``--frames`` new frames (2: 20 ms chunks, 10: 100 ms).
Paths, interleaved (one run of each, then the next round), median over ``--repeats``:

* ``per session, base``: the base revision's ``LipHeightTracker.push`` (its
  ``kernels.track``, positional slots) once per session a tick, loaded from git;
* ``per session``: today's ``LipHeightTracker.push`` once per session a tick (one record
  each, what ``Session.push`` runs);
* ``one call, compiled``: ``tracker.track_loop`` once a tick on one array of all the
  records, its slots, starts and counts made outside the timer (the compiled call
  alone; ``tracker.track``, which works them out, adds about 6 µs a call);
* ``one call, track_many``: the server's tick, ``batch.track_many`` once a tick on the
  sessions' trackers, their records in one ``tracker.Table`` kept across ticks, the
  features stacked as the analysis makes them (a ``batch.Stack``, made outside the
  timer: the analysis's), and each session's outputs split off (``TrackOut.rows``);
* ``one call, numpy``: ``tracker.track_numpy`` once a tick (the stage over arrays,
  vectorised over sessions).

Timer: ``time.perf_counter_ns`` around the tick calls only.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable, Sequence

import numpy as np

from bench.cost import SR, code_state, long_audio
from bench.stages import base_rev, old_module
from lipstream.core import formants, tracker, warm
from lipstream.core.batch import Stack, track_many
from lipstream.core.formants import FrameFeatures
from lipstream.core.params import make_params
from lipstream.core.pcm import Framer


def base_tracker(rev: str) -> type:
    """The base revision's ``LipHeightTracker`` with its own ``kernels.track``."""
    kernels = old_module(rev, "kernels")
    return old_module(rev, "lipheight", {"kernels": kernels}).LipHeightTracker  # type: ignore[no-any-return]


def features(seconds: float) -> FrameFeatures:
    x = long_audio(seconds).astype(np.float64) / 32768.0
    p = make_params(sample_rate=SR)
    fr = Framer(SR)
    w = np.concatenate([fr.push(x), fr.flush()])
    return formants.analyse(w, SR, p.lpc_cutoff_hz, p.lpc_order)


def session_frames(f: FrameFeatures, n: int, frames: int) -> list[FrameFeatures]:
    """``frames`` frames for each of ``n`` sessions, from offsets spread over ``f``."""
    out = []
    for s in range(n):
        start = (s * 7919) % max(1, len(f) - frames)
        out.append(f.rows(start, start + frames))
    return out


Run = Callable[[list[FrameFeatures], int], int]


def per_session(cls: type) -> Run:
    def run(parts: list[FrameFeatures], k: int) -> int:
        p = make_params(sample_rate=SR)
        trackers = [cls(p) for _ in parts]
        ns = 0
        for j in range(0, len(parts[0]), k):
            ticks = [f.rows(j, j + k) for f in parts]
            t = time.perf_counter_ns()
            for tr, part in zip(trackers, ticks, strict=True):
                tr.push(part)
            ns += time.perf_counter_ns() - t
        return ns

    return run


def one_loop(parts: list[FrameFeatures], k: int) -> int:
    p = make_params(sample_rate=SR)
    states = np.empty(len(parts), tracker.STATE)
    states[:] = tracker.new_state(p)[0]
    slots = np.arange(len(parts), dtype=np.int64)
    ns = 0
    for j in range(0, len(parts[0]), k):
        f = FrameFeatures.concat([f.rows(j, j + k) for f in parts])
        counts = np.full(len(parts), min(k, len(parts[0]) - j), np.int64)
        starts = slots * counts[0]
        t = time.perf_counter_ns()
        tracker.track_loop(
            states, slots, starts, counts, f.band_power, f.power, f.low_ratio, f.f1, f.f2, f.f0
        )
        ns += time.perf_counter_ns() - t
    return ns


def one_call(fn: Callable[..., object]) -> Run:
    def run(parts: list[FrameFeatures], k: int) -> int:
        p = make_params(sample_rate=SR)
        states = np.empty(len(parts), tracker.STATE)  # (as batch.track_many makes it)
        states[:] = tracker.new_state(p)[0]
        counts = np.array([min(k, len(parts[0]))] * len(parts), np.int64)
        ns = 0
        for j in range(0, len(parts[0]), k):
            stacked = FrameFeatures.concat([f.rows(j, j + k) for f in parts])
            counts[:] = [min(k, len(parts[0]) - j)] * len(parts)
            t = time.perf_counter_ns()
            fn(states, stacked, counts)
            ns += time.perf_counter_ns() - t
        return ns

    return run


def via_track_many(parts: list[FrameFeatures], k: int) -> int:
    p = make_params(sample_rate=SR)
    table = tracker.Table()
    trackers = [tracker.LipHeightTracker(p, table) for _ in parts]
    ns = 0
    for j in range(0, len(parts[0]), k):
        ticks = [f.rows(j, j + k) for f in parts]
        counts = [len(f) for f in ticks]
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(int).tolist()
        stack = Stack(FrameFeatures.concat(ticks), starts, counts)  # (as analysed)
        t = time.perf_counter_ns()
        out = track_many(table, trackers, stack)
        assert out is not None
        for a, n in zip(starts, counts, strict=True):
            out.rows(a, a + n)
        ns += time.perf_counter_ns() - t
    return ns


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sessions", type=int, nargs="+", default=[1, 10, 100, 1000])
    ap.add_argument("--frames", type=int, nargs="+", default=[2, 10])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--base", default=None, help="revision of the base (default: merge-base)")
    a = ap.parse_args(argv)
    warm.warm_up(("track",))
    rev = a.base or base_rev()
    paths: dict[str, Run] = {
        "per session, base": per_session(base_tracker(rev)),
        "per session": per_session(tracker.LipHeightTracker),
        "one call, compiled": one_loop,
        "one call, track_many": via_track_many,
        "one call, numpy": one_call(tracker.track_numpy),
    }
    f = features(max(60.0, a.seconds))
    frames_each = round(a.seconds * 100)
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"{code_state()} against base {rev[:8]}; {frames_each} frames a session; load {load}")
    print("| sessions | frames a tick | " + " | ".join(paths) + " |")
    print("|---|---|" + "---|" * len(paths))
    for n in a.sessions:
        parts = session_frames(f, n, frames_each)
        for k in a.frames:
            for run in paths.values():  # compile, first touches
                run([p.rows(0, 2 * k) for p in parts], k)
            times: dict[str, list[float]] = {name: [] for name in paths}
            for _ in range(a.repeats):
                for name, run in paths.items():
                    times[name].append(run(parts, k) / 1000.0 / (n * frames_each))
            row = " | ".join(f"{statistics.median(v):.3f}" for v in times.values())
            print(f"| {n} | {k} | {row} |", flush=True)


if __name__ == "__main__":
    main()
