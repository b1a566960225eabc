"""One analysis and tracker step per event-loop iteration for every session with audio
waiting.

Theory of operation
-------------------
A publisher's handler frames its audio message (``PublishProtocol.stage``), hands the
windows to :meth:`AnalysisBatcher.analyse` and awaits their features and tracker
outputs.  The first request of an iteration schedules :meth:`AnalysisBatcher._run` with
``call_soon``, so it runs after every handler that became ready in the same iteration
(the sockets one ``epoll`` call reported) has queued its windows: one
``formants.analyse`` call per analysis plan for all of them, the features left stacked
(``lipstream.core.batch.analyse_stacked``), then one ``tracker.track_loop`` call on them
for all of their sessions' trackers (``lipstream.core.batch.track_many``).  The records
live in the batcher's :attr:`AnalysisBatcher.table`, kept across steps: a session's
tracker moves in on its first step and frees its slot when the session is flushed or
dropped.  Each row's features and each session's tracker outputs are what it would get
alone, so batching changes no frame.  The handler then runs the rest of its session's
stages (``PublishProtocol.complete``) on its rows.

By default nothing waits for a batch to fill: a quiet server analyses each message at
once, a busy one (messages arriving while the previous step ran) gathers more per step,
which is when the per-call cost of numpy matters.  ``window_s`` > 0 makes the first
message of a step wait that long for others (``server.batch_window_ms``): more messages
per step from clients whose chunks are spread in time, for that much added latency.

A step takes at most :data:`MAX_ROWS` rows; the rest
goes to the next iteration, so sockets are served in between.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import NamedTuple

from lipstream.core import tracker
from lipstream.core.batch import analyse_stacked, track_many
from lipstream.core.formants import FrameFeatures
from lipstream.core.protocol import Staged
from lipstream.core.tracker import TrackOut

#: Rows (10 ms analysis frames) per step: 10 ms of CPU or so.
MAX_ROWS = 256


class Analysed(NamedTuple):
    """A staged message's features and, if it had a tracker record, its tracker outputs
    (the record advanced over them): ``PublishProtocol.complete(staged, *analysed)``."""

    features: FrameFeatures
    tracked: TrackOut | None


class AnalysisBatcher:
    """Collects staged audio of many sessions and analyses it together.

    ``on_step(requests, rows)`` is called after every step (for metrics).
    """

    def __init__(
        self, on_step: Callable[[int, int], None] | None = None, window_s: float = 0.0
    ) -> None:
        #: how long the first message of a step waits for others (0: the same iteration)
        self.window_s = window_s
        self._pending: list[tuple[Staged, asyncio.Future[Analysed]]] = []
        self._scheduled = False
        self._on_step = on_step
        #: the tracker records of the sessions this batcher has tracked (slots freed as
        #: they close)
        self.table = tracker.Table()

    def analyse(self, staged: Staged) -> asyncio.Future[Analysed]:
        """The features of ``staged.windows`` and their tracker outputs, from the next step."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[Analysed] = loop.create_future()
        self._pending.append((staged, fut))
        if not self._scheduled:
            self._scheduled = True
            if self.window_s > 0:
                loop.call_later(self.window_s, self._run)
            else:
                loop.call_soon(self._run)
        return fut

    def _run(self) -> None:
        self._scheduled = False
        take, rows = 0, 0
        for staged, _ in self._pending:
            if take and rows + staged.windows.shape[0] > MAX_ROWS:
                break
            rows += staged.windows.shape[0]
            take += 1
        batch, self._pending = self._pending[:take], self._pending[take:]
        if self._pending:
            self._scheduled = True
            asyncio.get_running_loop().call_soon(self._run)
        live = [(s, f) for s, f in batch if not f.done()]  # a handler may have been cancelled
        try:
            stack = analyse_stacked([(s.key, s.windows) for s, _ in live])
            out = track_many(self.table, [s.tracker for s, _ in live], stack)
        except Exception as exc:  # our bug: fail these sessions, not the server
            for _, f in live:
                if not f.done():
                    f.set_exception(exc)
            return
        feats = stack.features
        for (s, f), a, n in zip(live, stack.starts, stack.counts, strict=True):
            if not f.done():
                tr = None if s.tracker is None or out is None else out.rows(a, a + n)
                f.set_result(Analysed(feats.rows(a, a + n), tr))
        if self._on_step is not None:
            self._on_step(len(live), rows)
