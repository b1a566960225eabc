"""One analysis step for many sessions: the batched path of the engine.

``formants.analyse`` treats every window row on its own, so the windows of all
sessions that share an analysis plan (rate, window, cut-off, LPC order) can go through
one call — one set of FFTs, one Levinson recursion, one batched eigenvalue solve —
and each session gets exactly the features it would have computed alone (tested:
``tests/core/test_batch.py``).  A server collects the chunks that arrived in one tick
and calls :func:`push_many` once.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from lipstream.core import formants
from lipstream.core.errors import LipstreamError
from lipstream.core.formants import FrameFeatures
from lipstream.core.frames import Frame
from lipstream.core.session import Session

Chunk = bytes | bytearray | memoryview | npt.NDArray[np.generic]


def push_many(items: Sequence[tuple[Session, Chunk]]) -> list[list[Frame] | LipstreamError]:
    """``session.push(chunk)`` for every pair, with the analysis batched.

    Returns, per pair and in order, the frames or the error that session's chunk
    raised (a bad chunk is refused whole and touches no other session).  A session
    should appear at most once per call.
    """
    results: list[list[Frame] | LipstreamError] = [[] for _ in items]
    groups: dict[tuple[int, int, float, int], list[tuple[int, npt.NDArray[np.float64]]]] = {}
    for i, (session, chunk) in enumerate(items):
        try:
            windows = session.frame_audio(chunk)
        except LipstreamError as exc:
            results[i] = exc
            continue
        groups.setdefault(session.analysis_key(), []).append((i, windows))
    for (rate, _win, cutoff, order), members in groups.items():
        stacked = np.concatenate([w for _, w in members]) if members else np.zeros((0, 0))
        feats = formants.analyse(stacked, rate, cutoff, order)
        start = 0
        for i, w in members:
            n = w.shape[0]
            part = FrameFeatures(
                *(getattr(feats, f)[start : start + n] for f in FrameFeatures.__slots__)
            )
            start += n
            results[i] = items[i][0].features_in(part)
    return results
