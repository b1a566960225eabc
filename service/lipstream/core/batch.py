"""One analysis step for many sessions: the batched path of the engine.

``formants.analyse`` treats every window row on its own, so the windows of all
sessions that share an analysis plan (rate, window, cut-off, LPC order) can go through
one call — one set of FFTs, one Levinson recursion, one batched eigenvalue solve —
and each session gets exactly the features it would have computed alone (tested:
``tests/core/test_batch.py``).  A server collects the chunks that arrived in one tick
and calls :func:`push_many` once (or, with its own I/O between the halves,
``Session.frame_audio`` → :func:`analyse_many` → ``Session.features_in``, as the server
does: ``lipstream.server.batching``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import numpy as np
import numpy.typing as npt

from lipstream.core import formants
from lipstream.core.errors import LipstreamError
from lipstream.core.formants import AnalysisKey, FrameFeatures
from lipstream.core.frames import Frame
from lipstream.core.session import Session

Chunk = bytes | bytearray | memoryview | npt.NDArray[np.generic]


def analyse_many(
    items: Sequence[tuple[AnalysisKey, npt.NDArray[np.float64]]],
) -> list[FrameFeatures]:
    """The features of each ``(Session.analysis_key(), windows)`` pair, in order.

    Windows with equal keys go through one :func:`formants.analyse` call; each pair gets
    exactly the rows it would have got alone.
    """
    results: list[FrameFeatures | None] = [None] * len(items)
    groups: dict[AnalysisKey, list[int]] = {}
    for i, (key, _) in enumerate(items):
        groups.setdefault(key, []).append(i)
    for (rate, _win, cutoff, order), members in groups.items():
        stacked = (
            items[members[0]][1]
            if len(members) == 1
            else np.concatenate([items[i][1] for i in members])
        )
        feats = formants.analyse(stacked, rate, cutoff, order)
        start = 0
        for i in members:
            n = items[i][1].shape[0]
            results[i] = feats.rows(start, start + n)
            start += n
    return cast(list[FrameFeatures], results)  # every index is in exactly one group


def push_many(items: Sequence[tuple[Session, Chunk]]) -> list[list[Frame] | LipstreamError]:
    """``session.push(chunk)`` for every pair, with the analysis batched.

    Returns, per pair and in order, the frames or the error that session's chunk
    raised (a bad chunk is refused whole and touches no other session).  A session
    should appear at most once per call.
    """
    results: list[list[Frame] | LipstreamError] = [[] for _ in items]
    staged: list[tuple[int, tuple[AnalysisKey, npt.NDArray[np.float64]]]] = []
    for i, (session, chunk) in enumerate(items):
        try:
            windows = session.frame_audio(chunk)
        except LipstreamError as exc:
            results[i] = exc
            continue
        staged.append((i, (session.analysis_key(), windows)))
    feats = analyse_many([kw for _, kw in staged])
    for (i, _), f in zip(staged, feats, strict=True):
        results[i] = items[i][0].features_in(f)
    return results
