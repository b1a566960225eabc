"""CPU of the viseme stage and the output sets per frame, in-process.

    python -m bench.viseme_cost

One 26.7 s natural recording (mfa-michael's acoustic_corpus, 16 kHz) in 200 ms pushes
through a default Session three times: key + lip only, + viseme, + every output set;
``time.process_time``, best of 5.  The differences are the viseme stage (cues + model) and
the sets built from the viseme.
"""

from __future__ import annotations

import time

import numpy as np

from lipstream.core.session import Session, SessionConfig
from lipstream.core.sets import OUTPUTS
from training.corpus import load_natural


def run(x16: bytes, sr: int, outputs: frozenset[str]) -> tuple[float, int]:
    best, n = 1e9, 0
    step = sr // 10 * 2 * 2  # 200 ms of s16le
    for _ in range(5):
        s = Session(SessionConfig(sample_rate=sr, outputs=outputs))
        t0 = time.process_time()
        n = 0
        for i in range(0, len(x16), step):
            n += len(s.push(x16[i : i + step]))
        n += len(s.flush())
        best = min(best, time.process_time() - t0)
    return best, n


def main() -> None:
    utt = next(u for u in load_natural() if u.id.endswith("acoustic_corpus"))
    x, sr = utt.read()
    x16 = (np.clip(x, -1, 1) * 32767).astype("<i2").tobytes()
    dur = len(x) / sr
    a, n = run(x16, sr, frozenset({"key", "lip_height"}))
    b, _ = run(x16, sr, frozenset({"key", "lip_height", "viseme"}))
    c, _ = run(x16, sr, frozenset(OUTPUTS))
    print(
        f"{dur:.1f} s audio, {n} frames: key+lip {1000 * a / dur:.2f} ms/s, "
        f"+viseme {1000 * b / dur:.2f} ms/s, all outputs {1000 * c / dur:.2f} ms/s; "
        f"viseme stage {1e6 * (b - a) / n:.1f} µs/frame; sets {1e6 * (c - b) / n:.1f} µs/frame"
    )


if __name__ == "__main__":
    main()
