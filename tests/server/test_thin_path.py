"""The server's thin path: interruptible waits, `mouths` end to end, shared encodings, uvloop."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys

import msgpack
import pytest
from srvutil import WAIT, ahttp, make_config, speechlike, until_closed, ws_url
from websockets.asyncio.client import connect

from harness import LIPSTREAM, START, aspawn, astop, await_line
from lipstream import client
from lipstream.core.analyze import analyze_samples
from lipstream.server.app import App, running
from lipstream.server.interrupt import Reason, Waker
from lipstream.server.process import loop_factory

# --- Waker -------------------------------------------------------------------------------


async def test_an_interrupt_ends_the_wait_and_says_why() -> None:
    async def handler() -> tuple[object, Reason | None]:
        w = Waker()
        woken.set_result(w)
        got = await w.wait(asyncio.sleep(WAIT, "slept"))
        return got, w.reason

    woken: asyncio.Future[Waker] = asyncio.get_running_loop().create_future()
    t = asyncio.ensure_future(handler())
    w = await woken
    await asyncio.sleep(0)  # the handler is now in its wait
    w.interrupt(Reason.SHUTDOWN)
    w.interrupt(Reason.IDLE)  # the first reason wins
    assert await asyncio.wait_for(t, WAIT) == (None, Reason.SHUTDOWN)
    assert not t.cancelled()


async def test_an_interrupt_while_busy_ends_the_next_wait_at_once() -> None:
    w = Waker()
    w.interrupt(Reason.SHUTDOWN)  # not waiting: nothing is cancelled
    coro = asyncio.sleep(WAIT)
    assert await w.wait(coro) is None
    assert coro.cr_frame is None  # closed, never awaited


async def test_other_cancellations_pass_through() -> None:
    async def handler() -> None:
        await Waker().wait(asyncio.sleep(WAIT))

    t = asyncio.ensure_future(handler())
    await asyncio.sleep(0)
    t.cancel()
    with pytest.raises(asyncio.CancelledError):
        await t


async def test_the_idle_timer_counts_only_waits_for_input_and_rearms() -> None:
    w = Waker(idle_s=0.05)
    # A pause (not a wait for input) longer than idle_s is not idleness...
    assert await w.wait(asyncio.sleep(0.12, "paused")) == "paused"
    # ... and activity keeps re-arming it: five short input waits, each under idle_s.
    for _ in range(5):
        assert await w.wait(asyncio.sleep(0.01, "input"), idle=True) == "input"
    assert w.reason is None
    assert await w.wait(asyncio.sleep(WAIT), idle=True) is None
    assert w.reason is Reason.IDLE
    w.close()


# --- mouths over a real socket ------------------------------------------------------------


async def test_mouths_publisher_gets_the_same_frames_and_subscribers_get_mouth() -> None:
    async with running(make_config()) as app:
        x = speechlike(seconds=1.2)
        sub = await connect(ws_url(app, "/v1/subscribe?room=m"))
        assert json.loads(await sub.recv())["type"] == "subscribed"
        async with asyncio.timeout(WAIT):
            while app.hub.subscribers() < 1:
                await asyncio.sleep(0.01)
        grouped = await client.stream_samples(
            ws_url(app), x, 16000, mouths=True, room="m", chunk_samples=1000
        )
        assert grouped.started.mouths
        assert grouped.analyze_json() == analyze_samples(x, 16000).to_json()
        got, _ = await asyncio.wait_for(_until_ended(sub), WAIT)
        await sub.close()
        relayed = [msgpack.unpackb(m) for m in got if isinstance(m, bytes)]
        assert {d["type"] for d in relayed} == {"mouth"}
        assert [{k: v for k, v in d.items() if k not in ("type", "session")} for d in relayed] == [
            m.frame_dict() for m in grouped.frames
        ]
        sent = app.registry.get_sample_value("lipstream_frames_sent_total", {"role": "publish"})
        assert sent == len(grouped.frames)  # frames, not messages


async def test_mouths_on_the_wire_one_per_audio_message_that_decides_frames(app: App) -> None:
    x = speechlike(seconds=1.0).tobytes()
    async with connect(ws_url(app, "/v1/publish")) as ws:
        await ws.send(json.dumps({"type": "start", "v": 1, "sample_rate": 16000, "mouths": True}))
        assert json.loads(await ws.recv())["mouths"] is True
        step = 3200  # 100 ms: 2 or 3 frames at 24 fps
        for off in range(0, len(x), step):
            await ws.send(x[off : off + step])
        await ws.send('{"type":"end"}')
        got, code = await until_closed(ws)
    assert code == 1000
    batches = [msgpack.unpackb(m) for m in got if isinstance(m, bytes)]
    assert all(b["type"] == "mouths" and b["frames"] for b in batches)
    frames = [f for b in batches for f in b["frames"]]
    assert frames == analyze_samples(speechlike(seconds=1.0), 16000).to_json()["frames"]
    assert len(batches) <= len(x) // step + 1  # one per audio message at most (+ the flush)
    assert json.loads(got[-1])["frames"] == len(frames)


async def _until_ended(ws: object) -> tuple[list[str | bytes], None]:
    got: list[str | bytes] = []
    while True:
        m = await ws.recv()  # type: ignore[attr-defined]
        got.append(m)
        if isinstance(m, str) and json.loads(m)["type"] == "ended":
            return got, None


# --- the event loop ----------------------------------------------------------------------


def test_loop_factory_choices(monkeypatch: pytest.MonkeyPatch) -> None:
    import uvloop

    from lipstream.config import ConfigError

    assert loop_factory("asyncio") is None
    assert loop_factory("auto") is uvloop.new_event_loop
    monkeypatch.setitem(sys.modules, "uvloop", None)  # as if not installed
    assert loop_factory("auto") is None
    with pytest.raises(ConfigError, match=r"server\.event_loop='uvloop'"):
        loop_factory("uvloop")
    with pytest.raises(ConfigError, match=r"server\.event_loop='tokio'"):
        make_config(server={"event_loop": "tokio"})


@pytest.mark.parametrize(("choice", "loop"), [("auto", "uvloop"), ("asyncio", "asyncio")])
async def test_serve_on_either_loop_streams_the_analyze_frames(choice: str, loop: str) -> None:
    """`auto` is uvloop (installed by the test extra), `asyncio` the default loop; the
    "listening on" line names the one in use."""
    p = await aspawn(
        *LIPSTREAM,
        "serve",
        "--port",
        "0",
        "--log-level",
        "warning",
        stderr=asyncio.subprocess.PIPE,
        env={**os.environ, "LIPSTREAM_SERVER_EVENT_LOOP": choice},
    )
    try:
        assert p.stderr is not None
        m, _ = await await_line(p.stderr, r"listening on http://[^ ]+:(\d+) .*loop=(\w+)", START)
        assert m.group(2) == loop
        port = int(m.group(1))
        # Plain HTTP too: its connection class must work with either loop's transports.
        assert (await ahttp(port, "/healthz"))[:2] == (200, b"ok\n")
        status, body, _ = await ahttp(port, "/readyz")
        assert status == 200 and json.loads(body)["ready"] is True
        x = speechlike(seconds=1.0)
        r = await client.stream_samples(f"ws://127.0.0.1:{port}", x, 16000, mouths=True)
        assert r.analyze_json() == analyze_samples(x, 16000).to_json()
        p.send_signal(signal.SIGTERM)
        assert await asyncio.wait_for(p.wait(), WAIT) == 0
    finally:
        await astop(p)


# --- metrics as plain numbers ------------------------------------------------------------


def test_fast_metrics_export_what_prometheus_client_would() -> None:
    """The per-message metrics give the samples a Counter / Histogram would (``le`` is
    inclusive, as in Prometheus), read when the registry is scraped."""
    from prometheus_client import CollectorRegistry, Counter, Histogram

    from lipstream.server.metrics import CHUNK_BUCKETS, Metrics

    ours, theirs = CollectorRegistry(), CollectorRegistry()
    m = Metrics.create(ours)
    h = Histogram("lipstream_chunk_processing_seconds", "x", buckets=CHUNK_BUCKETS, registry=theirs)
    c = Counter("lipstream_frames_sent", "x", ["role"], registry=theirs)
    for x in (0.0025, 0.0, 0.019, 0.02, 0.0201, 3.0):
        m.chunk_seconds.observe(x)
        h.observe(x)
    m.frames_sent.values["subscribe"] += 7
    c.labels(role="subscribe").inc(7)

    def samples(reg: CollectorRegistry) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
        return {
            (s.name, tuple(sorted(s.labels.items()))): s.value
            for fam in reg.collect()
            for s in fam.samples
            if not s.name.endswith("_created")
        }

    got, want = samples(ours), samples(theirs)
    assert {k: v for k, v in got.items() if k in want} == want
    assert got[("lipstream_frames_sent_total", (("role", "publish"),))] == 0
