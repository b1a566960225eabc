"""The Redis broker: rooms across processes and machines through Redis pub/sub.

Its own module, so that redis-py (about half a second of imports on a busy machine) is
imported only by a server whose broker is Redis (:func:`lipstream.server.broker.make_broker`);
the default in-memory broker needs none of it.

Failure model: pub/sub is fire-and-forget, so while Redis is unreachable the
messages for other processes are dropped, not buffered (stale mouth states are
worthless), and the subscribers who missed them get a ``dropped`` notice. Publishing
never awaits Redis: messages go onto a bounded outgoing queue drained by one task. One
link state (``DOWN`` → ``UP`` → ``DOWN`` ...), measured end to end by a heartbeat,
logs each transition once, counts every failure in ``lipstream_broker_errors_total``,
and both directions reconnect by themselves with capped exponential back-off (see
:class:`RedisBroker`).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import enum
import logging
import os
import secrets
import time
from typing import Any

import msgpack
import redis.asyncio as aioredis
from redis.asyncio.retry import Retry
from redis.backoff import NoBackoff
from redis.exceptions import RedisError

from lipstream.config import BrokerConfig
from lipstream.core.protocol import (
    Ended,
    ProtocolError,
    ServerMessage,
    Started,
    server_message_from_dict,
)
from lipstream.server.metrics import Metrics
from lipstream.server.rooms import Hub

log = logging.getLogger("lipstream.broker")

#: Outgoing messages buffered for Redis before new ones are dropped.
OUTGOING_QUEUE = 4096
#: Most messages sent in one Redis pipeline.
BATCH = 256
#: How long start() waits for the first Redis connection.
STARTUP_WAIT_S = 2.0
#: Period of the end-to-end heartbeat (publish → own subscription).
HEARTBEAT_S = 0.5
#: No own heartbeat back for this long: the link is down.
HEARTBEAT_TIMEOUT_S = 2.5
#: A publish (or subscribe) that takes longer has failed (Redis paused, stalled, gone).
PUBLISH_TIMEOUT_S = 2.0
#: Sessions of other processes whose sequence numbers are remembered (LRU).
SEEN_SESSIONS = 4096
#: ``ended`` messages kept through an outage (the oldest go first beyond this).
HELD_ENDS = 1024


class Link(enum.Enum):
    DOWN = "down"
    UP = "up"


class RedisBroker:
    """Rooms across processes and machines through Redis pub/sub.

    Health is measured end to end: every :data:`HEARTBEAT_S` the sender publishes a
    heartbeat on its own channel, and the listener, subscribed to it, sees it come
    back. The link is ``UP`` while the last publish succeeded and the last own
    heartbeat came back less than :data:`HEARTBEAT_TIMEOUT_S` ago; anything else (a
    refused connection, a publish that times out because Redis paused writes, a pub/sub
    connection killed or silently dead) is ``DOWN`` and recovers by itself:

    * the sender, after a failed publish, drops what is queued (stale mouth states are
      worthless), replaces its connection, and probes with a heartbeat publish (capped
      exponential back-off) until one succeeds;
    * the listener reconnects and resubscribes when its connection fails, and also when
      publishing works but its own heartbeats stop arriving (a dead subscription).

    Loss is reported, not hidden: every relayed message carries a per-session sequence
    number; a receiving process that sees a gap (a message dropped by the sender while
    down or by Redis while the subscription was gone) puts a ``dropped`` notice with the
    gap's size in front of the next message for its local subscribers of that room.
    """

    def __init__(self, hub: Hub, config: BrokerConfig, metrics: Metrics) -> None:
        self.hub = hub
        self.config = config
        self.metrics = metrics
        self.origin = f"{os.getpid()}-{secrets.token_hex(4)}"
        #: (channel, data, is an ``ended``)
        self._out: asyncio.Queue[tuple[str, bytes, bool]] = asyncio.Queue(OUTGOING_QUEUE)
        #: ``ended`` messages an outage kept from other processes, sent once it is over
        self._held_ends: collections.deque[tuple[str, bytes, bool]] = collections.deque(
            maxlen=HELD_ENDS
        )
        #: wall-clock start of each publishing session of this process (its ``started``)
        self._t0: dict[str, float] = {}
        self._tasks: list[asyncio.Task[None]] = []
        self._link = Link.DOWN
        self._ever_up = False
        self._pub_client: aioredis.Redis | None = None
        self._sub_client: aioredis.Redis | None = None
        self._connected = asyncio.Event()
        self._pub_ok = False
        self._subscribed = False
        self._hb_seen = -1e9  # loop time an own heartbeat last came back
        self._pub_ok_since = -1e9  # loop time publishing last recovered
        self._hb_sent = 0
        #: next sequence number per publishing session of this process
        self._seq: dict[str, int] = {}
        #: last sequence number seen per session of other processes (bounded, LRU)
        self._seen: collections.OrderedDict[str, int] = collections.OrderedDict()
        self._last_error: tuple[str, BaseException | None] = ("connect", None)

    @property
    def heartbeat_channel(self) -> str:
        # Outside the rooms' pattern (prefix + "*"), so it can never be a room.
        return self.config.channel_prefix.rstrip(":") + "#heartbeat"

    def _new_client(self) -> aioredis.Redis:
        # No hidden retries inside redis-py: reconnecting is this class's job, and a
        # retrying publish would stall the outgoing queue.
        client: aioredis.Redis = aioredis.from_url(
            self.config.url,
            socket_connect_timeout=2.0,
            socket_timeout=PUBLISH_TIMEOUT_S,
            retry=Retry(NoBackoff(), 0),
        )
        return client

    async def start(self) -> None:
        self._pub_client = self._new_client()
        self._sub_client = self._new_client()
        self._tasks = [
            asyncio.create_task(self._listen(), name="redis-listen"),
            asyncio.create_task(self._send(), name="redis-send"),
            asyncio.create_task(self._heartbeat(), name="redis-heartbeat"),
        ]
        # Give Redis a moment so rooms span processes from the first connection on; if
        # it is not there, serve anyway (local rooms work) and keep reconnecting.
        try:
            await asyncio.wait_for(self._connected.wait(), STARTUP_WAIT_S)
        except TimeoutError:
            log.warning("redis broker not reachable at %s; starting without it", self._safe_url())

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        for c in (self._pub_client, self._sub_client):
            if c is not None:
                with contextlib.suppress(Exception):
                    await c.aclose()

    def status(self) -> str:
        return "ok" if self._link is Link.UP else "down"

    # -- state

    def _update(self) -> None:
        """Recompute the link state from its parts; log and count each transition once."""
        now = asyncio.get_running_loop().time()
        up = self._pub_ok and self._subscribed and now - self._hb_seen < HEARTBEAT_TIMEOUT_S
        new = Link.UP if up else Link.DOWN
        if new is Link.UP:
            self._connected.set()
        else:
            self._connected.clear()
        if new is self._link:
            return
        if new is Link.UP:
            log.info(
                "redis broker %s at %s",
                "reconnected" if self._ever_up else "connected",
                self._safe_url(),
            )
            self._ever_up = True
        else:
            op, exc = self._last_error
            log.warning(
                "redis broker lost (%s: %s); local sessions carry on, reconnecting",
                op,
                type(exc).__name__ if exc else "no heartbeat",
            )
        self._link = new

    def _failed(self, op: str, exc: BaseException | None) -> None:
        self.metrics.broker_errors.labels(op=op).inc()
        self._last_error = (op, exc)
        self._update()

    def _safe_url(self) -> str:
        # Never log a password in the URL.
        u = self.config.url
        if "@" in u:
            scheme, _, rest = u.partition("://")
            return f"{scheme}://***@{rest.split('@', 1)[1]}"
        return u

    # -- publishing

    def publish(self, room: str, message: ServerMessage) -> None:
        self.hub.deliver(room, message)
        sid = getattr(message, "session", None)
        seq, t0 = 0, None
        if isinstance(sid, str):
            seq = self._seq.get(sid, 0)
            if isinstance(message, Started):
                self._t0[sid] = time.time()
            t0 = self._t0.get(sid)
            if isinstance(message, Ended):
                self._seq.pop(sid, None)
                self._t0.pop(sid, None)
            else:
                self._seq[sid] = seq + 1
        env = {"o": self.origin, "s": seq, "t": t0, "m": message.to_dict()}
        is_end = isinstance(message, Ended)
        if not self._pub_ok:
            # Dropped for other processes (see the failure model above); the sequence
            # number went on, so their subscribers are told of the gap; an ``ended`` is
            # kept and sent once Redis is back, so their sessions end too.
            self.metrics.broker_errors.labels(op="dropped").inc()
            if is_end:
                self._held_ends.append(self._item(room, env, True))
            return
        try:
            self._out.put_nowait(self._item(room, env, is_end))
        except asyncio.QueueFull:
            self.metrics.broker_errors.labels(op="queue_full").inc()
            if is_end:
                self._held_ends.append(self._item(room, env, True))

    def _item(self, room: str, env: dict[str, Any], is_end: bool) -> tuple[str, bytes, bool]:
        data: bytes = msgpack.packb(env, use_bin_type=True)
        return self.config.channel_prefix + room, data, is_end

    async def _execute(self, batch: list[tuple[str, bytes, bool]]) -> None:
        client = self._pub_client
        assert client is not None, "start() first"
        # The socket timeout covers a Redis that accepts the connection but not the
        # write (CLIENT PAUSE WRITE, failover); this covers everything else.
        async with asyncio.timeout(PUBLISH_TIMEOUT_S):
            async with client.pipeline(transaction=False) as pipe:
                for ch, d, _ in batch:
                    pipe.publish(ch, d)
                await pipe.execute()

    def _heartbeat_message(self) -> tuple[str, bytes, bool]:
        self._hb_sent += 1
        data: bytes = msgpack.packb({"o": self.origin, "hb": self._hb_sent}, use_bin_type=True)
        return self.heartbeat_channel, data, False

    async def _send(self) -> None:
        while True:
            item = await self._out.get()
            batch = [item]
            while len(batch) < BATCH and not self._out.empty():
                batch.append(self._out.get_nowait())
            try:
                await self._execute(batch)
            except (RedisError, OSError, TimeoutError) as exc:
                self._held_ends.extend(item for item in batch if item[2])
                await self._recover_publishing(exc)

    async def _recover_publishing(self, exc: BaseException) -> None:
        """After a failed publish: drop the queue, new connection, probe until it works."""
        self._pub_ok = False
        self._failed("publish", exc)
        delay = 0.1
        while True:
            while not self._out.empty():  # stale by the time Redis is back (but ``ended``)
                item = self._out.get_nowait()
                if item[2]:
                    self._held_ends.append(item)
                self.metrics.broker_errors.labels(op="dropped").inc()
            old, self._pub_client = self._pub_client, self._new_client()
            if old is not None:
                with contextlib.suppress(Exception):
                    await old.aclose()
            try:
                await self._execute([self._heartbeat_message()])
            except (RedisError, OSError, TimeoutError) as e:
                self._failed("publish", e)
                await asyncio.sleep(delay)
                delay = min(delay * 2, self.config.reconnect_max_s)
                continue
            self._pub_ok = True
            # Heartbeats missed while publishing was down say nothing of the subscription.
            self._pub_ok_since = asyncio.get_running_loop().time()
            self._update()
            while self._held_ends:
                with contextlib.suppress(asyncio.QueueFull):
                    self._out.put_nowait(self._held_ends.popleft())
            return

    async def _heartbeat(self) -> None:
        """Publish a heartbeat every HEARTBEAT_S (through the outgoing queue, so a stall
        is seen even when no session publishes) and re-evaluate the link."""
        while True:
            if self._pub_ok:
                with contextlib.suppress(asyncio.QueueFull):
                    self._out.put_nowait(self._heartbeat_message())
            self._update()
            await asyncio.sleep(HEARTBEAT_S)

    # -- receiving

    async def _listen(self) -> None:
        delay = 0.1
        loop = asyncio.get_running_loop()
        first = True
        while True:
            client = self._sub_client
            assert client is not None, "start() first"
            pubsub = client.pubsub(ignore_subscribe_messages=True)
            try:
                async with asyncio.timeout(PUBLISH_TIMEOUT_S):
                    await pubsub.psubscribe(self.config.channel_prefix + "*")
                    await pubsub.subscribe(self.heartbeat_channel)
                if first:
                    # The first connection also proves that publishing will work.
                    self._pub_ok = True
                    first = False
                self._subscribed = True
                since = loop.time()
                delay = 0.1
                while True:
                    msg = await pubsub.get_message(timeout=HEARTBEAT_S / 2)
                    if msg is not None:
                        self._on_message(msg)
                    now = loop.time()
                    quiet = now - max(since, self._hb_seen, self._pub_ok_since)
                    if self._pub_ok and quiet > HEARTBEAT_TIMEOUT_S:
                        # Publishing works, but our own heartbeats stopped arriving:
                        # this subscription is dead (a dropped connection, no RST).
                        raise ConnectionError("no heartbeat on the subscription")
            except (RedisError, OSError, TimeoutError) as exc:
                self._subscribed = False
                self._failed("subscribe", exc)
                old, self._sub_client = self._sub_client, self._new_client()
                with contextlib.suppress(Exception):
                    await pubsub.aclose()
                if old is not None:
                    with contextlib.suppress(Exception):
                        await old.aclose()
            finally:
                self._subscribed = False
            await asyncio.sleep(delay)
            delay = min(delay * 2, self.config.reconnect_max_s)

    def _on_message(self, msg: dict[str, Any]) -> None:
        channel = msg.get("channel")
        data = msg.get("data")
        if not isinstance(channel, bytes) or not isinstance(data, bytes):
            return
        name = channel.decode("utf-8", "replace")
        try:
            env = msgpack.unpackb(data, raw=False)
            if not isinstance(env, dict):
                raise ValueError("not a map")
            if name == self.heartbeat_channel:
                if env.get("o") == self.origin:
                    self._hb_seen = asyncio.get_running_loop().time()
                    self._update()
                return
            if env.get("o") == self.origin:
                return
            message = server_message_from_dict(env.get("m"))
            seq = env.get("s")
        except (
            ProtocolError,
            ValueError,
            msgpack.ExtraData,
            msgpack.FormatError,
            msgpack.StackError,
        ):
            self.metrics.broker_errors.labels(op="decode").inc()
            return
        room = name[len(self.config.channel_prefix) :]
        sid = getattr(message, "session", None)
        if isinstance(sid, str) and isinstance(seq, int) and not isinstance(seq, bool):
            last = self._seen.pop(sid, None)
            if last is not None and seq > last + 1:
                self.hub.deliver_gap(room, seq - last - 1)
            elif last is None and seq > 0:
                # The session's start was lost here: a gap for the subscribers that were
                # there when it started (not for those who joined later).
                t0 = env.get("t")
                if isinstance(t0, (int, float)) and not isinstance(t0, bool):
                    self.hub.deliver_gap(room, seq, before=float(t0))
            if not isinstance(message, Ended):
                self._seen[sid] = seq
                while len(self._seen) > SEEN_SESSIONS:
                    self._seen.popitem(last=False)
        self.hub.deliver(room, message)
