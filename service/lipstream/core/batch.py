"""One analysis and tracker step for many sessions: the batched path of the engine.

``formants.analyse`` treats every window row on its own, so the windows of all
sessions that share an analysis plan (rate, window, cut-off, LPC order) can go through
one call — one set of FFTs, one Levinson recursion, one batched eigenvalue solve —
and each session gets exactly the features it would have computed alone (tested:
``tests/core/test_batch.py``).  The tracker then advances every session's record in one
``tracker.track`` call (:func:`track_many`; sessions are independent rows of it).  A
server collects the chunks that arrived in one tick and calls :func:`push_many` once
(or, with its own I/O between the halves, ``Session.frame_audio`` → :func:`analyse_many`
→ :func:`track_many` → ``Session.features_in``, as the server does:
``lipstream.server.batching``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import numpy as np
import numpy.typing as npt

from lipstream.core import formants, tracker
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


def track_many(
    items: Sequence[tuple[npt.NDArray[np.void] | None, FrameFeatures]],
) -> list[tracker.TrackOut | None]:
    """Each ``(Session.track_state(), features)`` pair's tracker outputs, in order, from
    one :func:`tracker.track` call; each record is advanced in place over its features.

    A pair without a record (None) gets None (its session tracks nothing); one without
    features takes part with a count of 0 and is left as it was.  A record should appear
    at most once per call.
    """
    results: list[tracker.TrackOut | None] = [None] * len(items)
    members: list[int] = []
    records: list[npt.NDArray[np.void]] = []
    parts: list[FrameFeatures] = []
    for i, (record, f) in enumerate(items):
        if record is not None:
            members.append(i)
            records.append(record)
            parts.append(f)
    if not members:
        return results
    if len(records) == 1:  # the record itself, and its outputs whole
        results[members[0]] = tracker.track(records[0], parts[0], np.array([len(parts[0])]))
        return results
    # Copied in one record at a time (np.concatenate of records costs 30 times as much,
    # and makes a copy of the dtype: bench/RESULTS.md, "The tracker stage, batched across
    # sessions"), and back after the call.
    states = np.empty(len(records), tracker.STATE)
    for k, record in enumerate(records):
        states[k] = record[0]
    sizes = [len(f) for f in parts]
    # tracker.track on the stacked features, with only the columns it reads stacked
    stacked = (
        np.concatenate([f.band_power for f in parts]),
        np.concatenate([f.power for f in parts]),
        np.concatenate([f.low_ratio for f in parts]),
        np.concatenate([f.f1 for f in parts]),
        np.concatenate([f.f2 for f in parts]),
        np.concatenate([f.f0 for f in parts]),
    )
    out = tracker.TrackOut(*tracker.track_loop(states, np.array(sizes, np.int64), *stacked))
    start = 0
    for k, (i, record, n) in enumerate(zip(members, records, sizes, strict=True)):
        record[0] = states[k]
        results[i] = out.rows(start, start + n)
        start += n
    return results


def push_many(items: Sequence[tuple[Session, Chunk]]) -> list[list[Frame] | LipstreamError]:
    """``session.push(chunk)`` for every pair, with the analysis and the tracker batched.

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
    states = [items[i][0].track_state() for i, _ in staged]
    tracked = track_many(list(zip(states, feats, strict=True)))
    for (i, _), f, tr in zip(staged, feats, tracked, strict=True):
        results[i] = items[i][0].features_in(f, tr)
    return results
