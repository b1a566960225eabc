"""SIGTERM: stop accepting, flush every session's last frames, close with 1001, exit 0."""

from __future__ import annotations

import asyncio
import json
import signal

from srvutil import WAIT, speechlike, start_server, until_closed
from websockets.asyncio.client import connect

from harness import astop
from lipstream.core.analyze import analyze_samples


async def test_sigterm_flushes_sessions_and_closes_with_1001() -> None:
    p, port = await start_server("--log-level", "warning")
    try:
        x = speechlike(seconds=2.0)
        sub = await connect(f"ws://127.0.0.1:{port}/v1/subscribe?room=r&format=json")
        assert json.loads(await sub.recv())["type"] == "subscribed"
        pub = await connect(f"ws://127.0.0.1:{port}/v1/publish?room=r")
        await pub.send(
            json.dumps({"type": "start", "v": 1, "sample_rate": 16000, "format": "json"})
        )
        assert json.loads(await pub.recv())["type"] == "started"
        await pub.send(x.tobytes())  # no "end": the shutdown must flush
        idle = await connect(f"ws://127.0.0.1:{port}/v1/publish")  # never started
        first = json.loads(await pub.recv())  # the server is mid-session
        assert first["type"] == "mouth"
        p.send_signal(signal.SIGTERM)
        rest, code = await until_closed(pub)
        msgs = [first, *(json.loads(m) for m in rest)]
        assert code == 1001
        assert msgs[-1]["type"] == "ended" and msgs[-1]["reason"] == "shutdown"
        frames = [
            {k: v for k, v in m.items() if k not in ("type", "session")}
            for m in msgs
            if m["type"] == "mouth"
        ]
        assert frames == analyze_samples(x, 16000).to_json()["frames"]  # every last frame
        sub_msgs, sub_code = await until_closed(sub)
        assert sub_code == 1001 and json.loads(sub_msgs[-1])["reason"] == "shutdown"
        _, idle_code = await until_closed(idle)
        assert idle_code == 1001
        assert await asyncio.wait_for(p.wait(), WAIT) == 0
    finally:
        await astop(p)
