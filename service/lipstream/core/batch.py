"""One analysis and tracker step for many sessions: the batched path of the engine.

``formants.analyse`` treats every window row on its own, so the windows of all
sessions that share an analysis plan (rate, window, cut-off, LPC order) can go through
one call — one set of FFTs, one Levinson recursion, one batched eigenvalue solve —
and each session gets exactly the features it would have computed alone (tested:
``tests/core/test_batch.py``).  The features stay stacked as that call made them
(:class:`Stack`), and the tracker advances every session's record in one
``tracker.track_loop`` call on them (:func:`track_many`): the records live in one
``tracker.Table`` kept across ticks, each session at its slot, so nothing is copied in
or out, and each session's outputs are the rows of its features (sessions are
independent rows of the call).  A server collects the chunks that arrived in one tick
and calls :func:`push_many` once (or, with its own I/O between the halves,
``Session.frame_audio`` → :func:`analyse_stacked` → :func:`track_many` →
``Session.features_in``, as the server does: ``lipstream.server.batching``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from lipstream.core import formants, tracker
from lipstream.core.errors import LipstreamError
from lipstream.core.formants import AnalysisKey, FrameFeatures
from lipstream.core.frames import Frame
from lipstream.core.params import Params
from lipstream.core.session import Session

Chunk = bytes | bytearray | memoryview | npt.NDArray[np.generic]


@dataclass(frozen=True, slots=True)
class Stack:
    """The features of a tick's items, stacked as the analysis made them: item ``i``'s
    are rows ``starts[i] : starts[i] + counts[i]`` of :attr:`features` (the items of one
    analysis plan in order, the plans one after the other)."""

    features: FrameFeatures
    starts: list[int]
    counts: list[int]

    def rows(self, i: int) -> FrameFeatures:
        """Item ``i``'s features (views)."""
        a = self.starts[i]
        return self.features.rows(a, a + self.counts[i])


def analyse_stacked(items: Sequence[tuple[AnalysisKey, npt.NDArray[np.float64]]]) -> Stack:
    """The features of every ``(Session.analysis_key(), windows)`` pair, stacked.

    Windows with equal keys go through one :func:`formants.analyse` call; each pair's rows
    are exactly those it would have got alone.  With more than one plan in the tick, the
    plans' features are concatenated (one copy of each row; none with one plan).
    """
    counts = [w.shape[0] for _, w in items]
    starts = [0] * len(items)
    groups: dict[AnalysisKey, list[int]] = {}
    for i, (key, _) in enumerate(items):
        groups.setdefault(key, []).append(i)
    parts: list[FrameFeatures] = []
    base = 0
    for (rate, _win, cutoff, order), members in groups.items():
        stacked = (
            items[members[0]][1]
            if len(members) == 1
            else np.concatenate([items[i][1] for i in members])
        )
        parts.append(formants.analyse(stacked, rate, cutoff, order))
        for i in members:
            starts[i] = base
            base += counts[i]
    if len(parts) == 1:
        features = parts[0]
    elif parts:
        features = FrameFeatures.concat(parts)
    else:  # no items: no rows (of the default plan)
        p = Params()
        features = formants.analyse(np.zeros((0, 2)), p.sample_rate, p.lpc_cutoff_hz, p.lpc_order)
    return Stack(features, starts, counts)


def analyse_many(
    items: Sequence[tuple[AnalysisKey, npt.NDArray[np.float64]]],
) -> list[FrameFeatures]:
    """The features of each ``(Session.analysis_key(), windows)`` pair, in order (views
    of :func:`analyse_stacked`'s)."""
    stack = analyse_stacked(items)
    return [stack.rows(i) for i in range(len(items))]


def track_many(
    table: tracker.Table,
    trackers: Sequence[tracker.LipHeightTracker | None],
    stack: Stack,
) -> tracker.TrackOut | None:
    """Advance each item's tracker over its rows of ``stack`` in one
    :func:`tracker.track_loop` call on ``table``; returns the outputs of every row of
    ``stack.features`` (item ``i``'s: ``out.rows(a, a + n)``, ``a, n = stack.starts[i],
    stack.counts[i]``), or None when no item has a tracker.

    ``trackers[i]``: item ``i``'s (``Session.batch_tracker()``; None: it tracks nothing).
    A tracker whose record is in another table (a session's own, before its first tick)
    is moved into ``table`` first, once.  A tracker should appear at most once per call.
    """
    slots: list[int] = []
    starts: list[int] = []
    counts: list[int] = []
    for tr, a, n in zip(trackers, stack.starts, stack.counts, strict=True):
        if tr is None:
            continue
        if tr.table is not table:
            tr.move_to(table)
        slots.append(tr.slot)
        starts.append(a)
        counts.append(n)
    if not slots:
        return None
    return tracker.loop_rows(
        table.records,
        np.array(slots, np.int64),
        np.array(starts, np.int64),
        np.array(counts, np.int64),
        stack.features,
    )


#: The table of :func:`push_many` calls that pass none (sessions free their slots when
#: they are flushed or dropped).
SHARED_TABLE = tracker.Table()


def push_many(
    items: Sequence[tuple[Session, Chunk]], table: tracker.Table | None = None
) -> list[list[Frame] | LipstreamError]:
    """``session.push(chunk)`` for every pair, with the analysis and the tracker batched
    (the trackers' records in ``table``, kept across calls; None: :data:`SHARED_TABLE`).

    Returns, per pair and in order, the frames or the error that session's chunk
    raised (a bad chunk is refused whole and touches no other session).  A session
    should appear at most once per call.
    """
    results: list[list[Frame] | LipstreamError] = [[] for _ in items]
    staged: list[int] = []
    keyed: list[tuple[AnalysisKey, npt.NDArray[np.float64]]] = []
    for i, (session, chunk) in enumerate(items):
        try:
            windows = session.frame_audio(chunk)
        except LipstreamError as exc:
            results[i] = exc
            continue
        staged.append(i)
        keyed.append((session.analysis_key(), windows))
    stack = analyse_stacked(keyed)
    trackers = [items[i][0].batch_tracker() for i in staged]
    out = track_many(SHARED_TABLE if table is None else table, trackers, stack)
    for k, (i, tr) in enumerate(zip(staged, trackers, strict=True)):
        a, n = stack.starts[k], stack.counts[k]
        tracked = None if tr is None or out is None else out.rows(a, a + n)
        results[i] = items[i][0].features_in(stack.features.rows(a, a + n), tracked)
    return results
