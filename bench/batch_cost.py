"""CPU per second of audio per session: each session pushed alone vs one batched
analysis step per tick for all sessions (``lipstream.core.batch.push_many``).

    python -m bench.batch_cost [--sessions 100] [--seconds 10] [--chunk-ms 100] [--repeats 3]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import numpy as np

from lipstream.core import warm
from lipstream.core.batch import push_many
from lipstream.core.session import Session, SessionConfig
from lipstream.core.settings import StreamSettings
from training.corpus import load_corpus


def speech(seconds: float) -> bytes:
    xs = [u.read()[0] for u in load_corpus("natural") if u.read()[1] == 16000]
    x = np.concatenate(xs)[: int(16000 * seconds)]
    return np.round(x * 32767).astype("<i2").tobytes()


def run(
    n: int, seconds: float, chunk_ms: float, batched: bool, outputs: frozenset[str] | None
) -> float:
    data = speech(seconds)
    step = int(16000 * chunk_ms / 1000) * 2
    settings = StreamSettings() if outputs is None else StreamSettings(outputs=tuple(outputs))
    sessions = [Session(SessionConfig(16000, settings=settings)) for _ in range(n)]
    t0 = time.process_time()
    for i in range(0, len(data), step):
        chunk = data[i : i + step]
        if batched:
            push_many([(s, chunk) for s in sessions])
        else:
            for s in sessions:
                s.push(chunk)
    for s in sessions:
        s.flush()
    cpu = time.process_time() - t0
    return 1000.0 * cpu / (n * seconds)


def main(argv: Sequence[str] | None = None) -> None:
    warm.warm_up()  # steady state: the kernels compile (or load) once per process
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sessions", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--chunk-ms", type=float, default=100.0)
    ap.add_argument("--repeats", type=int, default=3, help="runs per row; the median is shown")
    a = ap.parse_args(argv)
    print(f"{a.sessions} sessions x {a.seconds} s of 16 kHz speech, {a.chunk_ms:g} ms chunks")
    print(f"| path | outputs | ms CPU / audio s / session (median of {a.repeats}) | min | max |")
    print("|---|---|---|---|---|")
    for outputs, label in ((None, "all"), (frozenset({"key", "lip_height"}), "key + lip")):
        for batched in (False, True):
            args = (a.sessions, a.seconds, a.chunk_ms, batched, outputs)
            vs = [run(*args) for _ in range(a.repeats)]
            path = "batched per tick" if batched else "one push per session"
            print(f"| {path} | {label} | {np.median(vs):.2f} | {min(vs):.2f} | {max(vs):.2f} |")


if __name__ == "__main__":
    main()
