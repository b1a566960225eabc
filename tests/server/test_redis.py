"""The Redis broker against a real redis-server: rooms across processes, outages, reconnects.

The tests start ``redis-server`` themselves (Debian package ``redis-server``) on a free
port with a temporary directory, and fail (not skip) if it is missing.
"""

from __future__ import annotations

import asyncio
import json
import shutil
import signal
import socket
import subprocess
import urllib.request
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path

import pytest
from srvutil import WAIT, make_config, speechlike, start_server, ws_url
from websockets.asyncio.client import connect

from harness import astop, deadline, spawn, stop, wait_until
from lipstream import client
from lipstream.core.protocol import Dropped, Ended, Mouth, Started, decode_server
from lipstream.server.app import App, running


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class RedisServer:
    def __init__(self, tmp: Path) -> None:
        exe = shutil.which("redis-server")
        if exe is None:
            pytest.fail(
                "redis-server is not installed (Debian package redis-server); these tests need it"
            )
        self.exe, self.dir, self.port = exe, tmp, free_port()
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        self.proc = spawn(
            [
                self.exe,
                "--port",
                str(self.port),
                "--bind",
                "127.0.0.1",
                "--dir",
                str(self.dir),
                "--save",
                "",
                "--appendonly",
                "no",
            ],
            stdout=subprocess.DEVNULL,
        )
        wait_until(self.pong, "redis-server answering PING")

    def pong(self) -> bool:
        try:
            with socket.create_connection(("127.0.0.1", self.port), timeout=WAIT) as s:
                s.sendall(b"PING\r\n")
                return s.recv(16).startswith(b"+PONG")
        except OSError:
            return False

    def kill(self) -> None:
        assert self.proc is not None
        stop(self.proc, signal.SIGKILL)


@pytest.fixture
def redis_server(tmp_path: Path) -> Iterator[RedisServer]:
    r = RedisServer(tmp_path)
    r.start()
    try:
        yield r
    finally:
        if r.proc is not None and r.proc.poll() is None:
            r.kill()


async def until(cond: Callable[[], bool], what: str) -> None:
    async with asyncio.timeout(WAIT):
        while not cond():
            await asyncio.sleep(0.02)


async def room_roundtrip(
    pub_app: App, sub_app: App, room: str, seconds: float = 0.5
) -> tuple[list[object], list[Mouth]]:
    """Subscribe on one app, publish on the other; (what the subscriber got, publisher frames)."""
    got: list[object] = []

    async def sub() -> None:
        async for m in client.subscribe(ws_url(sub_app), room, format="json"):
            got.append(m)
            if isinstance(m, Ended):
                return

    t = asyncio.create_task(sub())
    await until(lambda: sub_app.hub.subscribers() >= 1, "subscribed")
    r = await client.stream_samples(ws_url(pub_app), speechlike(seconds=seconds), 16000, room=room)
    try:
        async with asyncio.timeout(deadline(5.0)):
            await t
    except TimeoutError:
        t.cancel()
    return got, r.frames


async def cross_ok(a: App, b: App) -> None:
    """Wait until a message published on ``a`` reaches ``b`` (subscriptions are async)."""
    for i in range(20):
        got, _ = await room_roundtrip(a, b, f"probe{i}", seconds=0.1)
        if any(isinstance(m, Ended) for m in got):
            return
    raise AssertionError("broker never delivered across apps")


@pytest.fixture
async def two_apps(redis_server: RedisServer) -> AsyncIterator[tuple[App, App, RedisServer]]:
    cfg = make_config(broker={"url": redis_server.url, "reconnect_max_s": 0.2})
    async with running(cfg) as a, running(cfg) as b:
        await until(lambda: a.broker.status() == "ok" and b.broker.status() == "ok", "connected")
        yield a, b, redis_server


async def test_rooms_span_processes(two_apps: tuple[App, App, RedisServer]) -> None:
    a, b, _ = two_apps
    await cross_ok(a, b)
    got, frames = await room_roundtrip(a, b, "stage")
    assert isinstance(got[0], Started)
    assert [m for m in got if isinstance(m, Mouth)] == frames
    assert isinstance(got[-1], Ended)


async def test_redis_outage_local_sessions_carry_on_and_broker_reconnects(
    two_apps: tuple[App, App, RedisServer],
) -> None:
    a, b, redis = two_apps
    await cross_ok(a, b)
    redis.kill()
    await until(lambda: a.broker.status() == "down" and b.broker.status() == "down", "outage seen")
    # Local publishing and local rooms still work.
    got, frames = await room_roundtrip(a, a, "local", seconds=1.0)
    assert [m for m in got if isinstance(m, Mouth)] == frames and len(frames) == 24
    errors = sum(
        a.registry.get_sample_value("lipstream_broker_errors_total", {"op": op}) or 0
        for op in ("subscribe", "connect", "publish")
    )
    assert errors >= 1
    status, body = await asyncio.to_thread(_get, a.port, "/readyz")
    assert status == 200 and json.loads(body)["broker"] == "down"
    # Redis comes back on the same port: the brokers reconnect on their own.
    redis.start()
    await until(lambda: a.broker.status() == "ok" and b.broker.status() == "ok", "reconnected")
    await cross_ok(a, b)
    got, frames = await room_roundtrip(a, b, "after")
    assert [m for m in got if isinstance(m, Mouth)] == frames


def _get(port: int, path: str) -> tuple[int, bytes]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=WAIT) as r:
        return r.status, r.read()


async def test_workers_share_the_port_and_rooms(redis_server: RedisServer) -> None:
    p, port = await start_server(
        "--workers", "2", "--broker", redis_server.url, "--log-level", "warning", listening=2
    )
    try:
        # Both workers' brokers are connected (each /readyz lands on either worker).
        ready: dict[int, str] = {}
        async with asyncio.timeout(WAIT):
            while len(ready) < 2 or set(ready.values()) != {"ok"}:
                _, body = await asyncio.to_thread(_get, port, "/readyz")
                r = json.loads(body)
                ready[r["worker"]] = r["broker"]
        url = f"ws://127.0.0.1:{port}"
        # Several subscribers: the kernel spreads them (and the publisher) over both workers.
        outs: list[list[object]] = [[] for _ in range(4)]
        subscribed = [asyncio.Event() for _ in outs]

        async def sub(out: list[object], ok: asyncio.Event) -> None:
            uri = f"{url}/v1/subscribe?room=w&format=json"
            async with connect(uri, open_timeout=WAIT) as ws:
                assert json.loads(await ws.recv())["type"] == "subscribed"
                ok.set()
                async for raw in ws:
                    m = decode_server(raw)
                    out.append(m)
                    if isinstance(m, Ended):
                        return

        tasks = [asyncio.create_task(sub(o, e)) for o, e in zip(outs, subscribed, strict=True)]
        async with asyncio.timeout(WAIT):
            await asyncio.gather(*(e.wait() for e in subscribed))
        r = await client.stream_samples(url, speechlike(seconds=0.5), 16000, room="w")
        async with asyncio.timeout(WAIT):
            await asyncio.gather(*tasks)
        frames = r.frames
        for o in outs:
            assert [m for m in o if isinstance(m, Mouth)] == frames
        p.send_signal(signal.SIGTERM)
        assert await asyncio.wait_for(p.wait(), WAIT) == 0
    finally:
        await astop(p)


async def test_single_process_serve_with_redis_flag(redis_server: RedisServer) -> None:
    p, port = await start_server("--broker", redis_server.url, "--log-level", "warning")
    try:
        status, _ = await asyncio.to_thread(_get, port, "/readyz")
        assert status == 200
        p.send_signal(signal.SIGTERM)
        assert await asyncio.wait_for(p.wait(), WAIT) == 0
    finally:
        await astop(p)


# --- recovery from any outage or stall -----------------------------------


def redis_cli(redis: RedisServer, *args: str) -> str:
    exe = shutil.which("redis-cli")
    if exe is None:
        pytest.fail("redis-cli is not installed (Debian package redis-tools)")
    r = subprocess.run(
        [exe, "-p", str(redis.port), *args], capture_output=True, text=True, timeout=WAIT
    )
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


async def _disrupt(how: str, redis: RedisServer) -> None:
    if how == "pause":  # a failover or a slow Redis (longer than any publish may take)
        await asyncio.to_thread(redis_cli, redis, "CLIENT", "PAUSE", "6000", "WRITE")
    elif how == "kill_restart":
        redis.kill()
        await asyncio.sleep(1.5)  # down for a while (the outage under test)
        redis.start()
    elif how in ("kill_pubsub", "kill_normal"):  # a dropped connection
        kind = how.split("_")[1]
        await asyncio.to_thread(redis_cli, redis, "CLIENT", "KILL", "TYPE", kind)
    else:
        raise AssertionError(how)


@pytest.mark.soak
@pytest.mark.parametrize("how", ["pause", "kill_restart", "kill_pubsub", "kill_normal"])
async def test_broker_recovers_by_itself_and_reports_what_was_lost(
    how: str, two_apps: tuple[App, App, RedisServer]
) -> None:
    """A stream from app ``a`` to a subscriber on app ``b`` through Redis; mid-stream,
    Redis pauses writes / dies and comes back / drops its connections. The subscriber
    gets every frame or a ``dropped`` notice in its place, and ``ended``; both brokers
    recover by themselves (``/readyz`` said ``down`` while they were down); afterwards a
    new session crosses processes whole."""
    a, b, redis = two_apps
    await cross_ok(a, b)
    got: list[object] = []

    async def sub() -> None:
        async for m in client.subscribe(ws_url(b), "live", format="json"):
            got.append(m)
            if isinstance(m, Ended):
                return

    t = asyncio.create_task(sub())
    await until(lambda: b.hub.subscribers() >= 1, "subscribed")
    # 20 s of audio: 5 s at once, then paced at 1.25 x real time by the server (≈ 12 s).
    pub = asyncio.create_task(
        client.stream_samples(ws_url(a), speechlike(seconds=20.0), 16000, room="live")
    )
    await asyncio.sleep(1.0)
    down_seen: list[str] = []

    async def watch() -> None:
        while True:
            _, body = await asyncio.to_thread(_get, a.port, "/readyz")
            down_seen.append(json.loads(body)["broker"])
            await asyncio.sleep(0.1)

    watcher = asyncio.create_task(watch())
    try:
        await _disrupt(how, redis)
        r = await asyncio.wait_for(pub, WAIT)
        async with asyncio.timeout(WAIT):
            await t
        await until(lambda: a.broker.status() == "ok" and b.broker.status() == "ok", "healed")
    finally:
        watcher.cancel()
    mouths = [m for m in got if isinstance(m, Mouth)]
    drops = [m for m in got if isinstance(m, Dropped)]
    assert isinstance(got[-1], Ended), got[-5:]
    assert len(mouths) + sum(d.count for d in drops) == len(r.frames), (len(mouths), drops)
    assert mouths == [f for f in r.frames if f in mouths]  # in order, unchanged
    if how in ("pause", "kill_restart"):
        assert drops and "down" in down_seen, (drops, set(down_seen))
    # A new session afterwards crosses processes whole.
    got2, frames2 = await room_roundtrip(a, b, "after")
    assert [m for m in got2 if isinstance(m, Mouth)] == frames2 and isinstance(got2[-1], Ended)


@pytest.mark.soak
async def test_sessions_that_end_or_start_during_an_outage_still_end(
    two_apps: tuple[App, App, RedisServer],
) -> None:
    """A session that ends while Redis pauses writes, and one that runs entirely inside
    the pause: a subscriber on the other process gets a ``dropped`` notice for every
    message it missed (the lost ``started`` included) and each session's ``ended``."""
    a, b, redis = two_apps
    await cross_ok(a, b)
    got: list[object] = []

    async def sub() -> None:
        async for m in client.subscribe(ws_url(b), "edge", format="json"):
            got.append(m)
            if sum(isinstance(x, Ended) for x in got) == 2:
                return

    t = asyncio.create_task(sub())
    await until(lambda: b.hub.subscribers() >= 1, "subscribed")
    # X: 7 s of audio, 5 s at once and the rest paced (≈ 1.6 s): it ends inside the pause.
    x = asyncio.create_task(
        client.stream_samples(ws_url(a), speechlike(seconds=7.0), 16000, room="edge")
    )
    await until(lambda: any(isinstance(m, Started) for m in got), "X started across")
    await asyncio.to_thread(redis_cli, redis, "CLIENT", "PAUSE", "6000", "WRITE")
    rx = await asyncio.wait_for(x, WAIT)
    await until(lambda: a.broker.status() == "down", "the pause seen")
    # Y: a whole session inside the pause.
    ry = await client.stream_samples(ws_url(a), speechlike(seconds=0.5), 16000, room="edge")
    try:
        async with asyncio.timeout(WAIT):
            await t
    except TimeoutError:
        raise AssertionError(f"no ended for both: {[type(m).__name__ for m in got][-5:]}") from None
    mouths = [m for m in got if isinstance(m, Mouth)]
    dropped = sum(m.count for m in got if isinstance(m, Dropped))
    ends = [m for m in got if isinstance(m, Ended)]
    assert [e.session for e in ends] == [rx.started.session, ry.started.session]
    assert len(mouths) + dropped == len(rx.frames) + len(ry.frames) + 1  # + Y's started
    assert dropped > 0
    # Each notice stands exactly where its gap is: before the next message of the
    # session that lost them (X's ended for X's tail, Y's ended for Y), so each session
    # is whole, counted on its own.
    per: dict[str, list[int]] = {}
    pending = 0
    for m in got:
        if isinstance(m, Dropped):
            pending += m.count
            continue
        row = per.setdefault(getattr(m, "session", ""), [0, 0])
        row[0] += isinstance(m, Mouth)
        row[1] += pending
        pending = 0
    assert per[rx.started.session][0] + per[rx.started.session][1] == len(rx.frames), per
    assert per[ry.started.session] == [0, len(ry.frames) + 1], per
