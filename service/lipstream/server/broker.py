"""Brokers: how a publisher's room messages reach subscribers in other processes.

Every broker first delivers to this process's :class:`~.rooms.Hub` directly, so local
subscribers never depend on anything external. :class:`RedisBroker` also forwards the
message through Redis pub/sub (channel ``<prefix><room>``) and delivers what other
processes publish; messages it sent itself are recognised by an origin id and skipped.

Failure model (Redis): pub/sub is fire-and-forget, so while Redis is unreachable the
messages for other processes are dropped, not buffered (stale mouth states are
worthless). Publishing never awaits Redis: messages go onto a bounded outgoing queue
drained by one task. One connection-state machine (``DOWN`` → ``UP`` → ``DOWN`` ...)
logs each transition once, counts every failure in ``lipstream_broker_errors_total``,
and reconnects with capped exponential back-off.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import os
import secrets
from typing import Any, Protocol

import msgpack
import redis.asyncio as aioredis
from redis.asyncio.retry import Retry
from redis.backoff import NoBackoff
from redis.exceptions import RedisError

from lipstream.config import BrokerConfig
from lipstream.core.protocol import ProtocolError, ServerMessage, server_message_from_dict
from lipstream.server.metrics import Metrics
from lipstream.server.rooms import Hub

log = logging.getLogger("lipstream.broker")

#: Outgoing messages buffered for Redis before new ones are dropped.
OUTGOING_QUEUE = 4096
#: Most messages sent in one Redis pipeline.
BATCH = 256
#: How long start() waits for the first Redis connection.
STARTUP_WAIT_S = 2.0


class Broker(Protocol):
    hub: Hub

    async def start(self) -> None: ...

    async def close(self) -> None: ...

    def publish(self, room: str, message: ServerMessage) -> None:
        """Deliver ``message`` to the room's subscribers everywhere; never blocks or raises."""

    def status(self) -> str:
        """ "ok", or "down" when the broker cannot reach other processes."""


class MemoryBroker:
    """Rooms within this process only (the default)."""

    def __init__(self, hub: Hub) -> None:
        self.hub = hub

    async def start(self) -> None:
        return None

    async def close(self) -> None:
        return None

    def publish(self, room: str, message: ServerMessage) -> None:
        self.hub.deliver(room, message)

    def status(self) -> str:
        return "ok"


class Link(enum.Enum):
    DOWN = "down"
    UP = "up"


class RedisBroker:
    """Rooms across processes and machines through Redis pub/sub."""

    def __init__(self, hub: Hub, config: BrokerConfig, metrics: Metrics) -> None:
        self.hub = hub
        self.config = config
        self.metrics = metrics
        self.origin = f"{os.getpid()}-{secrets.token_hex(4)}"
        self._out: asyncio.Queue[tuple[str, bytes]] = asyncio.Queue(OUTGOING_QUEUE)
        self._tasks: list[asyncio.Task[None]] = []
        self._link = Link.DOWN
        self._ever_up = False
        self._client: aioredis.Redis | None = None
        self._connected = asyncio.Event()

    def _new_client(self) -> aioredis.Redis:
        # No hidden retries inside redis-py: reconnecting is this class's job, and a
        # retrying publish would stall the outgoing queue.
        client: aioredis.Redis = aioredis.from_url(
            self.config.url,
            socket_connect_timeout=2.0,
            socket_timeout=5.0,
            retry=Retry(NoBackoff(), 0),
            health_check_interval=5,
        )
        return client

    async def start(self) -> None:
        self._client = self._new_client()
        self._tasks = [
            asyncio.create_task(self._listen(), name="redis-listen"),
            asyncio.create_task(self._send(), name="redis-send"),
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
        if self._client is not None:
            with contextlib.suppress(Exception):
                await self._client.aclose()

    def status(self) -> str:
        return "ok" if self._link is Link.UP else "down"

    # -- state

    def _set_link(self, new: Link, op: str = "", exc: BaseException | None = None) -> None:
        if new is Link.DOWN:
            self.metrics.broker_errors.labels(op=op).inc()
            self._connected.clear()
        else:
            self._connected.set()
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
            log.warning(
                "redis broker lost (%s: %s); local sessions carry on, reconnecting",
                op,
                type(exc).__name__ if exc else "?",
            )
        self._link = new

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
        if self._link is not Link.UP:
            return  # dropped for other processes: see the failure model above
        data: bytes = msgpack.packb({"o": self.origin, "m": message.to_dict()}, use_bin_type=True)
        try:
            self._out.put_nowait((self.config.channel_prefix + room, data))
        except asyncio.QueueFull:
            self.metrics.broker_errors.labels(op="queue_full").inc()

    async def _send(self) -> None:
        while True:
            channel, data = await self._out.get()
            batch = [(channel, data)]
            while len(batch) < BATCH and not self._out.empty():
                batch.append(self._out.get_nowait())
            client = self._client
            if client is None:
                continue
            try:
                async with client.pipeline(transaction=False) as pipe:
                    for ch, d in batch:
                        pipe.publish(ch, d)
                    await pipe.execute()
            except (RedisError, OSError) as exc:
                self._set_link(Link.DOWN, "publish", exc)

    # -- receiving

    async def _listen(self) -> None:
        delay = 0.1
        while True:
            client = self._client
            assert client is not None, "start() first"
            pubsub = client.pubsub(ignore_subscribe_messages=True)
            try:
                await pubsub.psubscribe(self.config.channel_prefix + "*")
                self._set_link(Link.UP)
                delay = 0.1
                while True:
                    msg = await pubsub.get_message(timeout=1.0)
                    if msg is not None:
                        self._on_message(msg)
            except (RedisError, OSError) as exc:
                self._set_link(Link.DOWN, "subscribe" if self._link is Link.UP else "connect", exc)
            finally:
                with contextlib.suppress(Exception):
                    await pubsub.aclose()
            await asyncio.sleep(delay)
            delay = min(delay * 2, self.config.reconnect_max_s)

    def _on_message(self, msg: dict[str, Any]) -> None:
        channel = msg.get("channel")
        data = msg.get("data")
        if not isinstance(channel, bytes) or not isinstance(data, bytes):
            return
        room = channel.decode("utf-8", "replace")[len(self.config.channel_prefix) :]
        try:
            env = msgpack.unpackb(data, raw=False)
            if not isinstance(env, dict) or env.get("o") == self.origin:
                return
            message = server_message_from_dict(env.get("m"))
        except (
            ProtocolError,
            ValueError,
            msgpack.ExtraData,
            msgpack.FormatError,
            msgpack.StackError,
        ):
            self.metrics.broker_errors.labels(op="decode").inc()
            return
        self.hub.deliver(room, message)


def make_broker(config: BrokerConfig, hub: Hub, metrics: Metrics) -> Broker:
    if config.kind == "memory":
        return MemoryBroker(hub)
    return RedisBroker(hub, config, metrics)
