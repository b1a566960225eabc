"""The batched analysis path: one step per event-loop iteration, frames unchanged."""

from __future__ import annotations

import asyncio
import json

import msgpack
import numpy as np
from srvutil import WAIT, make_config, open_publisher, speechlike, until_closed

from harness import deadline
from lipstream.core.protocol import (
    Error,
    Limits,
    Mouth,
    PublishProtocol,
    Staged,
    encode_json,
)
from lipstream.server.app import App, running
from lipstream.server.batching import MAX_ROWS, AnalysisBatcher


def _start(**kw: object) -> str:
    return json.dumps({"type": "start", "v": 1, "sample_rate": 16000, "format": "json", **kw})


def _via_stage(proto: PublishProtocol, msg: str | bytes) -> list[str]:
    from lipstream.core.batch import analyse_many

    got = proto.stage(msg)
    if isinstance(got, Staged):
        (feats,) = analyse_many([(got.key, got.windows)])
        got = proto.complete(got, feats)
    return [encode_json(m) for m in got]  # type: ignore[arg-type]


def test_stage_and_complete_equal_receive() -> None:
    x = speechlike(seconds=2.0).tobytes()
    a, b = PublishProtocol("s", Limits()), PublishProtocol("s", Limits())
    msgs: list[str | bytes] = [_start(), *(x[i : i + 3202] for i in range(0, len(x), 3202))]
    msgs += [b"", json.dumps({"type": "end"})]
    one = [encode_json(m) for msg in msgs for m in a.receive(msg)]  # type: ignore[arg-type]
    two = [m for msg in msgs for m in _via_stage(b, msg)]
    assert one == two
    assert sum('"mouth"' in m for m in one) > 40


def test_stage_refuses_like_receive() -> None:
    a, b = PublishProtocol("s", Limits()), PublishProtocol("s", Limits())
    for p in (a, b):
        p.receive(_start())
    # odd byte count: an error naming it, sticky, before anything is analysed
    assert [encode_json(m) for m in a.receive(b"abc")] == _via_stage(b, b"abc")  # type: ignore[arg-type]
    c = PublishProtocol("c", Limits())
    c.receive(_start())
    out = c.stage(b"abc")
    assert isinstance(out, list) and isinstance(out[0], Error) and "3 bytes" in out[0].message
    # audio before start
    d = PublishProtocol("d", Limits())
    out = d.stage(b"\0\0")
    assert isinstance(out, list) and isinstance(out[0], Error) and out[0].code.value == "bad_state"


async def test_requests_of_one_iteration_share_one_step() -> None:
    steps: list[tuple[int, int]] = []
    batcher = AnalysisBatcher(lambda n, rows: steps.append((n, rows)))
    protos = [PublishProtocol(f"s{i}", Limits()) for i in range(5)]
    x = speechlike(seconds=0.5).tobytes()
    staged = []
    for p in protos:
        p.receive(_start())
        s = p.stage(x)
        assert isinstance(s, Staged)
        staged.append(s)
    feats = await asyncio.gather(*(batcher.analyse(s) for s in staged))
    assert steps == [(5, sum(s.windows.shape[0] for s in staged))]
    # the step tracked them too, each session's record advanced in place over its frames,
    # in the batcher's table (moved there from the session's own on its first step)
    assert all(a.tracked is not None and len(a.tracked) == len(a.features) for a in feats)
    for s, a in zip(staged, feats, strict=True):
        assert s.tracker is not None and s.tracker.table is batcher.table
        assert s.tracker.state[0]["n_hist"] == len(a.features)
    assert len(batcher.table) == 5
    alone = PublishProtocol("a", Limits())
    alone.receive(_start())
    ref = [m for m in alone.receive(x) if isinstance(m, Mouth)]
    got = [m for m in protos[3].complete(staged[3], *feats[3]) if isinstance(m, Mouth)]
    assert [m.fields for m in got] == [m.fields for m in ref] and len(ref) > 5
    for p in protos:
        p.finish()  # flushed: the slots are free again
    assert len(batcher.table) == 0


async def test_a_big_step_is_split_so_sockets_are_served() -> None:
    steps: list[tuple[int, int]] = []
    batcher = AnalysisBatcher(lambda n, rows: steps.append((n, rows)))
    rng = np.random.default_rng(0)
    staged = [Staged((16000, 512, 5000.0, 12), rng.standard_normal((60, 513))) for _ in range(10)]
    await asyncio.gather(*(batcher.analyse(s) for s in staged))
    assert sum(n for n, _ in steps) == 10 and len(steps) > 1
    assert all(rows <= MAX_ROWS for _, rows in steps)


async def _stream(app: App, x: bytes, chunk: int) -> list[dict[str, object]]:
    ws = await open_publisher(app, format="msgpack")
    for i in range(0, len(x), chunk):
        await ws.send(x[i : i + chunk])
    await ws.send(json.dumps({"type": "end"}))
    got, _ = await until_closed(ws)
    frames = [msgpack.unpackb(m) for m in got if isinstance(m, bytes)]
    return [{k: v for k, v in f.items() if k != "session"} for f in frames]


async def test_concurrent_publishers_get_what_they_get_alone() -> None:
    """Eight publishers at once through the batched server equal one through an
    unbatched server; the step histogram shows messages were analysed together."""
    signals = [speechlike(seconds=1.5, seed=k).tobytes() for k in range(8)]
    async with running(make_config(server={"batch_analysis": False})) as plain:
        alone = [await _stream(plain, x, 640) for x in signals]
    async with running(make_config()) as app:
        async with asyncio.timeout(WAIT):
            together = await asyncio.gather(*(_stream(app, x, 640) for x in signals))
        count = app.registry.get_sample_value("lipstream_analysis_step_sessions_count")
        total = app.registry.get_sample_value("lipstream_analysis_step_sessions_sum")
    assert together == alone
    assert all(len(f) > 30 for f in alone)
    # Every audio message was analysed in exactly one step (how many shared a step
    # depends on timing here; the next test pins the sharing itself).
    assert count is not None and count >= 1
    assert total == 8 * (len(signals[0]) // 640 + (len(signals[0]) % 640 > 0))


async def test_messages_waiting_together_are_analysed_in_one_step() -> None:
    """Eight publishers' chunks, all in the server's sockets when its loop next runs, are
    analysed in one step: the batcher's guarantee (one step per loop iteration)."""
    async with running(make_config()) as app:
        pubs = [await open_publisher(app, format="json") for _ in range(8)]
        x = speechlike(seconds=0.2).tobytes()
        # ws.send writes to the socket without yielding to the loop (no back-pressure for
        # 6 KiB), and the server shares this loop: it reads all eight in one iteration.
        for ws in pubs:
            await ws.send(x)
        async with asyncio.timeout(WAIT):
            for ws in pubs:
                assert json.loads(await ws.recv())["type"] == "mouth"
                await ws.close()
        count = app.registry.get_sample_value("lipstream_analysis_step_sessions_count")
        total = app.registry.get_sample_value("lipstream_analysis_step_sessions_sum")
    assert (count, total) == (1, 8)


async def test_a_window_gathers_messages_spread_in_time() -> None:
    """With a window, messages a few ms apart share a step; without, they do not."""
    rng = np.random.default_rng(1)
    key = (16000, 512, 5000.0, 12)

    async def spread(batcher: AnalysisBatcher) -> None:
        futs = []
        for _ in range(4):
            futs.append(batcher.analyse(Staged(key, rng.standard_normal((3, 513)))))
            await asyncio.sleep(0.002)
        await asyncio.gather(*futs)

    for window, expect in ((0.0, [1, 1, 1, 1]), (deadline(0.2), [4])):
        steps: list[int] = []
        await spread(AnalysisBatcher(lambda n, rows, s=steps: s.append(n), window_s=window))
        assert steps == expect, (window, steps)


def test_batch_window_is_validated() -> None:
    import pytest

    from lipstream.config import ConfigError

    with pytest.raises(ConfigError, match=r"server.batch_window_ms=-1.0 must be in \[0, 50\]"):
        make_config(server={"batch_window_ms": -1.0})


async def test_the_configured_window_reaches_the_batcher() -> None:
    async with running(make_config(server={"batch_window_ms": 30.0})) as app:
        assert app._batcher is not None and app._batcher.window_s == 0.03
    async with running(make_config(server={"batch_analysis": False})) as app:
        assert app._batcher is None


async def test_the_event_loop_lag_is_observed() -> None:
    """lipstream_event_loop_lag_seconds gets a sample every 100 ms while serving."""
    async with running(make_config()) as app, asyncio.timeout(WAIT):
        while True:
            n = app.registry.get_sample_value("lipstream_event_loop_lag_seconds_count")
            if n is not None and n >= 2:
                break
            await asyncio.sleep(0.1)
        lag = app.registry.get_sample_value("lipstream_event_loop_lag_seconds_sum")
        assert lag is not None and lag >= 0.0
