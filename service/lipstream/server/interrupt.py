"""Waking a connection's handler without a task or an ``asyncio.wait`` per message.

Theory of operation
-------------------
A connection handler spends its life awaiting one thing at a time: the next WebSocket
message (``ws.recv()``), the real-time gate's pause, or a subscriber's queue. Three
events must be able to end such a wait: the server shutting down, an idle publisher's
timeout, and (for a subscriber) its peer sending something or going away.

Racing each wait against those events with ``asyncio.wait`` costs a task and a set of
futures per message. Instead, each handler owns one :class:`Waker`. It awaits through
:meth:`Waker.wait`, which marks the handler *interruptible* for the duration; whoever
needs it to stop calls :meth:`Waker.interrupt` with a :class:`Reason`, which cancels the
handler's task only if it is in such a wait (the awaited calls are cancel-safe:
``ws.recv()``, ``Subscription.get()`` and ``asyncio.sleep`` lose nothing when
cancelled), and otherwise leaves the reason for the next :meth:`wait` to return at
once. The cancellation is taken back (``Task.uncancel``) so the handler goes on to
flush and close normally; any other cancellation propagates untouched.

The idle timeout is a single timer per handler, re-armed lazily: it fires
``idle_s`` after it was armed, and if the handler has received since, it re-arms for
the remaining time instead of interrupting. So it costs one timer per ``idle_s``, not
one per message.
"""

from __future__ import annotations

import asyncio
import enum
from collections.abc import Awaitable
from typing import TypeVar

T = TypeVar("T")


class Reason(enum.Enum):
    SHUTDOWN = "shutdown"  #: the server is draining
    IDLE = "idle"  #: a publisher received nothing for ``idle_s``
    INPUT = "input"  #: a subscriber sent a message (not allowed)
    DISCONNECT = "disconnect"  #: a subscriber's (or a WHIP publisher's) peer went away
    END = "end"  #: a WHIP publisher's session was ended by its client (DELETE)


class Waker:
    """One handler's interruptible waits. Create it inside the handler's task.

    Args:
        idle_s: interrupt with :attr:`Reason.IDLE` once a wait with ``idle=True`` has
            lasted this long (``None``: never).
    """

    __slots__ = ("_handle", "_idle_s", "_loop", "_ours", "_since", "_task", "_waiting", "reason")

    def __init__(self, idle_s: float | None = None) -> None:
        task = asyncio.current_task()
        assert task is not None, "a Waker belongs to a task"
        self._task = task
        self._loop = asyncio.get_running_loop()
        self._idle_s = idle_s
        #: 0: not waiting; 1: in a wait that shutdown may end; 2: one idleness may end too
        self._waiting = 0
        self._since = 0.0
        self._ours = False
        self._handle: asyncio.TimerHandle | None = None
        #: why the handler was interrupted (the first reason wins); None while it runs on
        self.reason: Reason | None = None
        if idle_s is not None:
            self._handle = self._loop.call_later(idle_s, self._idle_check)

    @property
    def task(self) -> asyncio.Task[object]:
        return self._task

    async def wait(self, aw: Awaitable[T], *, idle: bool = False) -> T | None:
        """``await aw``, or ``None`` if interrupted (then :attr:`reason` says why).

        ``idle``: this wait counts towards the idle timeout (the wait for input).
        If :attr:`reason` is already set, ``aw`` is not awaited (it is closed) and
        ``None`` is returned at once.
        """
        if self.reason is not None:
            close = getattr(aw, "close", None)
            if close is not None:
                close()  # a coroutine never awaited: close it, no warning
            return None
        if idle:
            self._since = self._loop.time()
        self._waiting = 2 if idle else 1
        try:
            return await aw
        except asyncio.CancelledError:
            if self._ours:
                self._ours = False
                if self._task.uncancel() == 0:
                    return None
            raise
        finally:
            self._waiting = 0

    def interrupt(self, reason: Reason) -> None:
        """End the handler's current wait (or its next one) with ``reason``."""
        if self.reason is None:
            self.reason = reason
        if self._waiting and not self._ours:
            self._waiting = 0
            self._ours = True
            self._task.cancel()

    def close(self) -> None:
        """Stop the idle timer (when the handler ends)."""
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None

    def _idle_check(self) -> None:
        assert self._idle_s is not None
        now = self._loop.time()
        if self._waiting == 2:
            due = self._since + self._idle_s
            if now >= due:
                self._handle = None
                self.interrupt(Reason.IDLE)
                return
        else:
            # Busy, or paused by the gate: a wait for input can start no earlier than
            # now, so its deadline is at least idle_s away.
            due = now + self._idle_s
        self._handle = self._loop.call_at(due, self._idle_check)
