"""Rooms: any number of subscribers; a slow one never delays anyone; drops reported in-band."""

from __future__ import annotations

import asyncio
import json
import socket
from typing import Any

import msgpack
import pytest
from srvutil import WAIT, make_config, speechlike, until_closed, ws_url
from websockets.asyncio.client import connect

from harness import LIPSTREAM, aspawn, astop
from lipstream import client
from lipstream.core.protocol import Dropped, Ended, Mouth, Started
from lipstream.server.app import App, running
from lipstream.server.rooms import HARD_CAP_FACTOR, Hub, Subscription


def test_subscription_drops_oldest_and_reports_where() -> None:
    drops: list[int] = []
    s = Subscription("r", 3, drops.append)
    msgs = [Mouth("s", i, i * 100, i / 24) for i in range(10)]
    for m in msgs:
        s.put(m)
    assert s.get_nowait() == Dropped(7, 7)
    assert [s.get_nowait() for _ in range(3)] == msgs[7:]
    assert s.get_nowait() is None
    s.put(msgs[0])
    assert s.get_nowait() == msgs[0]
    assert sum(drops) == 7 and s.dropped_total == 7


def test_subscription_keeps_a_burst_that_is_young_and_drops_what_is_old() -> None:
    """Over ``maxlen``, only messages older than ``max_lag_s`` are dropped."""
    now = [0.0]
    s = Subscription("r", 3, max_lag_s=1.0, clock=lambda: now[0])
    msgs = [Mouth("s", i, i * 100, i / 24) for i in range(10)]
    for m in msgs:  # a burst: all at once
        s.put(m)
    assert len(s) == 10
    assert [s.get_nowait() for _ in range(2)] == msgs[:2]  # read on time: nothing lost
    now[0] = 1.5  # the reader stalls past max_lag_s: the oldest go, down to maxlen
    s.put(msgs[0])
    assert s.get_nowait() == Dropped(6, 6)
    assert [s.get_nowait() for _ in range(3)] == [*msgs[-2:], msgs[0]]
    # However young, no more than maxlen × HARD_CAP_FACTOR are held.
    for _ in range(3 * HARD_CAP_FACTOR + 5):
        s.put(msgs[1])
    assert len(s) == 3 * HARD_CAP_FACTOR


def test_hub_fans_out_and_forgets_empty_rooms() -> None:
    h = Hub()
    a, b = h.subscribe("r", 5), h.subscribe("r", 5)
    assert (
        h.deliver("r", Mouth("s", 0, 0, 0.0)) == 2
        and h.deliver("other", Mouth("s", 0, 0, 0.0)) == 0
    )
    h.unsubscribe(a)
    h.unsubscribe(b)
    assert h.rooms() == 0


async def _collect_room(
    url: str, room: str, fmt: str, ready: asyncio.Event, out: list[object]
) -> None:
    async for m in client.subscribe(url, room, format=fmt):
        out.append(m)
        if isinstance(m, Ended):
            return


async def test_subscribers_get_exactly_the_publishers_frames(app: App) -> None:
    url = ws_url(app)
    outs: list[list[object]] = [[], [], []]
    ready = asyncio.Event()
    tasks = [
        asyncio.create_task(_collect_room(url, "stage-1", fmt, ready, out))
        for fmt, out in zip(["msgpack", "json", "msgpack"], outs, strict=True)
    ]
    async with asyncio.timeout(WAIT):
        while app.hub.subscribers() < 3:
            await asyncio.sleep(0.01)
    other_room: list[object] = []
    stray = asyncio.create_task(_collect_room(url, "elsewhere", "json", ready, other_room))
    r = await client.stream_samples(
        url, speechlike(seconds=1.0), 16000, room="stage-1", chunk_samples=800
    )
    async with asyncio.timeout(WAIT):
        await asyncio.gather(*tasks)
    for out in outs:
        assert isinstance(out[0], Started) and out[0].session == r.started.session
        assert [m for m in out if isinstance(m, Mouth)] == r.frames
        assert isinstance(out[-1], Ended) and out[-1].reason == "end"
    assert other_room == []
    stray.cancel()
    assert app.registry.get_sample_value(
        "lipstream_frames_sent_total", {"role": "subscribe"}
    ) == 3 * len(r.frames)


async def test_a_stuck_subscriber_never_delays_the_publisher() -> None:
    # A small queue and write buffer, and no real-time pacing, so the stuck subscriber
    # overflows quickly.
    cfg = make_config(
        limits={
            "subscriber_queue": 16,
            "subscriber_max_lag_s": 0.05,
            "ws_write_limit": 1024,
            "realtime_ratio": 1000.0,
        }
    )
    async with running(cfg) as app:
        # A client socket with a tiny receive buffer that we stop reading from.
        raw = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
        raw.connect(("127.0.0.1", app.port))
        stuck = await connect(
            ws_url(app, "/v1/subscribe?room=r&format=json"), sock=raw, max_queue=1
        )
        stuck.transport.pause_reading()
        fine: list[object] = []
        ready = asyncio.Event()
        t = asyncio.create_task(_collect_room(ws_url(app), "r", "json", ready, fine))
        async with asyncio.timeout(WAIT):
            while app.hub.subscribers() < 2:
                await asyncio.sleep(0.01)
        r = await client.stream_samples(
            ws_url(app), speechlike(seconds=60.0), 16000, room="r", chunk_samples=1600
        )
        assert len(r.frames) == 60 * 24  # the publisher got everything, undelayed by `stuck`
        async with asyncio.timeout(WAIT):
            await t
        # The other subscriber saw the end; whatever it may have missed is accounted for.
        got_fine = [m for m in fine if isinstance(m, Mouth)]
        assert isinstance(fine[-1], Ended)
        assert len(got_fine) + sum(m.count for m in fine if isinstance(m, Dropped)) == len(r.frames)
        # The stuck one dropped frames, oldest first, and is told so in-band.
        stuck.transport.resume_reading()
        got: list[dict[str, object]] = []
        async with asyncio.timeout(WAIT):
            while True:
                m = await stuck.recv()
                d = json.loads(m) if isinstance(m, str) else msgpack.unpackb(m)
                got.append(d)
                if d["type"] == "ended":
                    break
        dropped = [d for d in got if d["type"] == "dropped"]
        assert dropped, "the stuck subscriber should have overflowed"
        mouths = [d for d in got if d["type"] == "mouth"]
        assert len(mouths) + sum(int(d["count"]) for d in dropped) == len(r.frames)  # type: ignore[call-overload]
        assert mouths[-1]["frame"] == r.frames[-1].frame  # the newest ones survive
        assert (
            app.registry.get_sample_value("lipstream_dropped_frames_total") >= dropped[-1]["total"]
        )  # type: ignore[operator]
        await stuck.close()


async def test_subscriber_that_talks_is_closed(app: App) -> None:
    async with connect(ws_url(app, "/v1/subscribe?room=r")) as ws:
        assert json.loads(await ws.recv())["type"] == "subscribed"
        await ws.send("hello")
        got, code = await until_closed(ws)
    assert json.loads(got[-1])["code"] == "bad_state" and code == 4409


async def test_publisher_disconnect_ends_the_room_session(app: App) -> None:
    sub = await connect(ws_url(app, "/v1/subscribe?room=r&format=json"))
    assert json.loads(await sub.recv())["type"] == "subscribed"
    async with connect(ws_url(app, "/v1/publish?room=r")) as pub:
        await pub.send(json.dumps({"type": "start", "v": 1, "sample_rate": 16000}))
        await pub.recv()
        await pub.send(speechlike(seconds=0.5).tobytes())
    got: list[dict[str, object]] = []
    async with asyncio.timeout(WAIT):
        while not got or got[-1]["type"] != "ended":
            got.append(json.loads(await sub.recv()))
    assert got[-1]["reason"] == "disconnect"
    assert [d["frame"] for d in got if d["type"] == "mouth"] == list(range(12))
    await sub.close()


async def test_subscribe_cli_prints_json_lines(app: App) -> None:
    p = await aspawn(
        *LIPSTREAM,
        "subscribe",
        "--url",
        ws_url(app),
        "--room",
        "cli",
        "--count",
        "5",
        stdout=asyncio.subprocess.PIPE,
    )
    try:
        async with asyncio.timeout(WAIT):
            while app.hub.subscribers() < 1:
                await asyncio.sleep(0.01)
        r = await client.stream_samples(ws_url(app), speechlike(seconds=0.5), 16000, room="cli")
        out, _ = await asyncio.wait_for(p.communicate(), WAIT)
    finally:
        await astop(p)
    assert p.returncode == 0
    lines = [json.loads(x) for x in out.decode().splitlines()]
    mouths = [d for d in lines if d["type"] == "mouth"]
    assert len(mouths) == 5 and mouths[0]["frame"] == r.frames[0].frame


@pytest.mark.parametrize(
    ("what", "kw", "n_frames"),
    [
        # the whole utterance's frames come at ``end``, in one burst
        ("offline", {"filter": "offline"}, 16 * 24 + 1),
        # fps 60 and 8.2 s audio messages (the most max_audio_bytes allows): 492 per message
        ("fps60", {"fps": 60, "chunk_samples": 131072}, 16 * 60 + 1),
    ],
)
async def test_a_subscriber_that_keeps_up_loses_nothing(
    app: App, what: str, kw: dict[str, Any], n_frames: int
) -> None:
    got: list[object] = []
    t = asyncio.create_task(_collect_room(ws_url(app), "burst", "msgpack", asyncio.Event(), got))
    async with asyncio.timeout(WAIT):
        while app.hub.subscribers() < 1:
            await asyncio.sleep(0.01)
    r = await client.stream_samples(
        ws_url(app), speechlike(seconds=16.0), 16000, room="burst", **kw
    )
    async with asyncio.timeout(WAIT):
        await t
    assert abs(len(r.frames) - n_frames) <= 1, len(r.frames)
    assert not [m for m in got if isinstance(m, Dropped)]
    assert [m for m in got if isinstance(m, Mouth)] == r.frames
    assert isinstance(got[-1], Ended)
    assert app.registry.get_sample_value("lipstream_dropped_frames_total") == 0


async def test_a_gap_upstream_is_announced_where_it_is_not_before_what_is_queued() -> None:
    """Messages still queued came before the gap: the ``dropped`` notice for messages
    lost upstream goes after them, just before the next message (at a session boundary
    the notice would otherwise count for the previous session)."""
    sub = Subscription("r", maxlen=16)
    a_end = Ended("A", 10, 1000, "end")
    b_start = Mouth("B", 3, 2000, 0.125)
    sub.put(a_end)
    sub.note_gap(3)  # B's started and two frames never arrived
    sub.put(b_start)
    out = [sub.get_nowait() for _ in range(3)]
    assert out == [a_end, Dropped(3, 3), b_start]
    assert sub.get_nowait() is None
    # With nothing queued the notice comes at once, and a trimmed gap joins the drop.
    sub.note_gap(2)
    assert sub.get_nowait() == Dropped(2, 5)
