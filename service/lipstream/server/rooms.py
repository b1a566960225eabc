"""Rooms: fan-out of a publisher's messages to any number of subscribers, in this process.

A slow or stuck subscriber must never delay the publisher or the other subscribers
(websockets ``docs/topics/broadcast.rst``). So delivery never awaits: each subscriber
has a bounded queue (:class:`Subscription`: by count and age); when it is over its
bounds the *oldest* message is dropped (late mouth states are worthless; the newest
are what an avatar should show), the drop is counted,
and the subscriber's sender tells it in-band with a ``dropped`` message placed exactly
where the gap is. Only the subscriber's own sender task awaits its socket.
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import Callable

from lipstream.core.protocol import Dropped, ServerMessage

#: However young its messages, a queue never holds more than this × ``maxlen``.
HARD_CAP_FACTOR = 64


class Subscription:
    """One subscriber's bounded queue. ``put`` never blocks; ``get`` waits for a message.

    Bounded by count *and* age: the oldest message is dropped when more than ``maxlen``
    are queued and it has waited longer than ``max_lag_s`` (checked on every put and
    get). So a subscriber that keeps up loses nothing however many messages one audio
    message yields at once (``filter=offline`` sends a whole utterance's frames on
    ``end``; fps 60 and long messages hundreds), while one that falls more than
    ``max_lag_s`` behind loses the oldest. Memory is bounded regardless: at most
    ``maxlen`` × :data:`HARD_CAP_FACTOR` references (messages are shared by all
    subscribers, not copied).
    """

    def __init__(
        self,
        room: str,
        maxlen: int,
        on_drop: Callable[[int], None] = lambda n: None,
        max_lag_s: float = 0.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        assert maxlen >= 1, "queue length must be >= 1"
        self.room = room
        self.maxlen = maxlen
        self.max_lag_s = max_lag_s
        self.hard_cap = maxlen * HARD_CAP_FACTOR
        self._clock = clock
        #: (put time, message, messages lost upstream just before it)
        self._queue: deque[tuple[float, ServerMessage, int]] = deque()
        #: lost upstream before the next message put (a gap behind what is queued)
        self._gap_next = 0
        self._ready = asyncio.Event()
        self._on_drop = on_drop
        self._pending_drops = 0
        #: drops over the whole subscription
        self.dropped_total = 0
        self.closed = False
        #: wall-clock time of subscribing (compared with a publisher's session start)
        self.created_at = time.time()

    def __len__(self) -> int:
        return len(self._queue)

    def _trim(self, now: float) -> None:
        q = self._queue
        dropped = 0
        gaps = 0
        while len(q) > self.hard_cap or (len(q) > self.maxlen and now - q[0][0] >= self.max_lag_s):
            gaps += q.popleft()[2]  # a gap before a dropped message joins the drop
            dropped += 1
        self._pending_drops += gaps
        if dropped:
            self._pending_drops += dropped
            self.dropped_total += dropped
            self._on_drop(dropped)

    def put(self, message: ServerMessage) -> None:
        """Queue ``message``; drop the oldest ones that are over the bounds (and count them)."""
        if self.closed:
            return
        now = self._clock()
        self._queue.append((now, message, self._gap_next))
        self._gap_next = 0
        self._trim(now)
        self._ready.set()

    def note_gap(self, n: int) -> None:
        """``n`` messages for this subscriber were lost upstream (the broker): report them
        in-band, just before the next message put, behind what is already queued (the
        messages before the gap are still to come: a notice in front of them would name
        the wrong place, at a session boundary the wrong session)."""
        if self.closed or n <= 0:
            return
        if self._queue:
            self._gap_next += n
        else:
            self._pending_drops += n
        self.dropped_total += n
        self._on_drop(n)
        self._ready.set()

    def get_nowait(self) -> ServerMessage | None:
        """The next message to send: a ``Dropped`` notice first if messages were lost."""
        if self._queue:
            self._trim(self._clock())
        if self._pending_drops:
            n, self._pending_drops = self._pending_drops, 0
            return Dropped(n, self.dropped_total)
        if self._queue:
            t, m, gap = self._queue[0]
            if gap:
                self._queue[0] = (t, m, 0)
                return Dropped(gap, self.dropped_total)
            return self._queue.popleft()[1]
        if self._gap_next:  # a gap no message followed (yet)
            n, self._gap_next = self._gap_next, 0
            return Dropped(n, self.dropped_total)
        self._ready.clear()
        return None

    async def get(self) -> ServerMessage:
        """Wait for the next message (cancel-safe: nothing is lost on cancellation)."""
        while True:
            m = self.get_nowait()
            if m is not None:
                return m
            await self._ready.wait()

    def close(self) -> None:
        self.closed = True
        self._queue.clear()


class Hub:
    """Rooms of this process: room name → its local subscriptions."""

    def __init__(self, max_lag_s: float = 0.0) -> None:
        self._rooms: dict[str, set[Subscription]] = {}
        self.max_lag_s = max_lag_s

    def subscribe(
        self, room: str, maxlen: int, on_drop: Callable[[int], None] = lambda n: None
    ) -> Subscription:
        sub = Subscription(room, maxlen, on_drop, self.max_lag_s)
        self._rooms.setdefault(room, set()).add(sub)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        sub.close()
        subs = self._rooms.get(sub.room)
        if subs is not None:
            subs.discard(sub)
            if not subs:
                del self._rooms[sub.room]

    def deliver(self, room: str, message: ServerMessage) -> int:
        """Put ``message`` on every local subscriber's queue of ``room``; never blocks."""
        subs = self._rooms.get(room, ())
        for s in subs:
            s.put(message)
        return len(subs)

    def deliver_gap(self, room: str, n: int, before: float | None = None) -> int:
        """Tell the local subscribers of ``room`` that ``n`` messages were lost upstream:
        all of them, or (``before``, a ``time.time()``) those subscribed before then."""
        told = 0
        for s in self._rooms.get(room, ()):
            if before is None or s.created_at < before:
                s.note_gap(n)
                told += 1
        return told

    def rooms(self) -> int:
        return len(self._rooms)

    def subscribers(self) -> int:
        return sum(len(s) for s in self._rooms.values())
