"""What the server logs at info: a line per session start and end, not a line
per static file, probe or scrape (websockets' "HTTP response sent", kept at debug)."""

from __future__ import annotations

import asyncio
import logging
import re

import pytest
from srvutil import WAIT, ahttp, speechlike, wav_bytes, ws_url

from lipstream import client
from lipstream.core.protocol import Ended
from lipstream.server.app import App


def _info(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.INFO]


async def test_info_log_is_one_line_per_session_start_and_end(
    app: App, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO)
    for path in ("/", "/app/style.css", "/img/mouth/key-0.svg", "/healthz", "/readyz", "/metrics"):
        assert (await ahttp(app, path))[0] == 200, path
    status, _, _ = await ahttp(
        app, "/v1/analyze", method="POST", body=wav_bytes(speechlike(seconds=0.3), 16000)
    )
    assert status == 200
    sub = asyncio.ensure_future(_one_subscription(app))
    async with asyncio.timeout(WAIT):
        while app.hub.subscribers() < 1:
            await asyncio.sleep(0.01)
    r = await client.stream_samples(ws_url(app), speechlike(seconds=0.5), 16000, room="logged")
    with pytest.raises(client.ClientError):
        await client.stream_samples(ws_url(app), speechlike(seconds=0.1), 16000, room="bad room!")
    await asyncio.wait_for(sub, WAIT)
    async with asyncio.timeout(WAIT):  # the server sees the subscriber go
        while app.hub.subscribers() > 0:
            await asyncio.sleep(0.01)
    assert r.ended is not None
    sid, frames = r.started.session, r.ended.frames

    info = _info(caplog)
    noise = [m for m in info if m.startswith(("HTTP response sent", "connection "))]
    assert not noise, info
    started = [m for m in info if m.startswith(f"session {sid} started")]
    ended = [m for m in info if m.startswith(f"session {sid} ended")]
    assert len(started) == 1 and len(ended) == 1, info
    assert "room=logged" in started[0] and "sample_rate=16000" in started[0], started
    assert re.fullmatch(rf"session {sid} ended: end, {frames} frames, 0\.50 s of audio", ended[0])
    assert [m for m in info if m.startswith("subscriber")] == [
        "subscriber joined room logged (format=msgpack)",
        "subscriber left room logged",
    ], info
    assert [m for m in info if m.startswith("analyze:")] == ["analyze: HTTP 200, format=json"]
    # A refused handshake: one line with the server's reason (websockets' own line for
    # it, "HTTP response sent (400 ...)", is at debug with the rest).
    assert [m for m in info if m.startswith("handshake refused")] == [
        "handshake refused: HTTP 400 malformed: room='bad room!' must match "
        r"[A-Za-z0-9_.:\-]{1,64}"
    ], info
    # Eight HTTP answers and three WebSockets: the lines above and nothing per request.
    assert len(info) == 6, info


async def _one_subscription(app: App) -> None:
    async for m in client.subscribe(ws_url(app), "logged"):
        if isinstance(m, Ended):
            return


async def test_the_static_file_lines_are_still_there_at_debug(
    app: App, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG, logger="websockets.server")
    assert (await ahttp(app, "/app/style.css"))[0] == 200
    lines = [(r.levelno, r.getMessage()) for r in caplog.records if r.name == "websockets.server"]
    assert (logging.DEBUG, "HTTP response sent (200 OK)") in lines, lines
    assert not [m for lvl, m in lines if lvl >= logging.INFO], lines
