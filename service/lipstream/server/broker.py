"""Brokers: how a publisher's room messages reach subscribers in other processes.

Every broker first delivers to this process's :class:`~.rooms.Hub` directly, so local
subscribers never depend on anything external. :class:`MemoryBroker` (the default) is
that alone: rooms within this process. The Redis broker
(:class:`lipstream.server.redis_broker.RedisBroker`, with its failure model) also
forwards the message through Redis pub/sub (channel ``<prefix><room>``) and delivers
what other processes publish; messages it sent itself are recognised by an origin id
and skipped. :func:`make_broker` imports it (and redis-py) only when the configuration
names Redis, so the default server does not load redis-py
(``tests/server/test_startup_imports.py``).
"""

from __future__ import annotations

from typing import Protocol

from lipstream.config import BrokerConfig
from lipstream.core.protocol import ServerMessage
from lipstream.server.metrics import Metrics
from lipstream.server.rooms import Hub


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


def make_broker(config: BrokerConfig, hub: Hub, metrics: Metrics) -> Broker:
    if config.kind == "memory":
        return MemoryBroker(hub)
    from lipstream.server.redis_broker import RedisBroker

    return RedisBroker(hub, config, metrics)
