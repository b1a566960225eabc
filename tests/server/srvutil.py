"""Shared helpers: an in-process server on a free loopback port, a ``lipstream serve``
child process, test audio, raw sockets."""

from __future__ import annotations

import asyncio
import io
import json
import os
import urllib.error
import urllib.request
from typing import Any

import numpy as np
from scipy.io import wavfile
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from harness import LIPSTREAM, START, WAIT, arun, aspawn, astop, await_line
from lipstream.config import Config
from lipstream.server.app import App


def make_config(**groups: dict[str, Any]) -> Config:
    server = {"host": "127.0.0.1", "port": 0, "drain_timeout_s": 5.0, **groups.pop("server", {})}
    return Config().with_(server=server, **groups)


def ws_url(app: App, path: str = "") -> str:
    return f"ws://127.0.0.1:{app.port}{path}"


def speechlike(sr: int = 16000, seconds: float = 1.0, seed: int = 0) -> np.ndarray:
    """Syllable-rate gated voiced signal plus a little noise, int16."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(sr * seconds)) / sr
    gate = (np.sin(2 * np.pi * 3.0 * t) > -0.2).astype(np.float64)
    x = gate * (0.4 * np.sin(2 * np.pi * 150 * t) + 0.3 * np.sin(2 * np.pi * 650 * t))
    x += 0.01 * rng.standard_normal(t.size)
    return (np.clip(x, -1, 1) * 20000).astype(np.int16)


def wav_bytes(x: np.ndarray, sr: int) -> bytes:
    buf = io.BytesIO()
    wavfile.write(buf, sr, x)
    return buf.getvalue()


def http(
    app_or_port: App | int,
    path: str,
    *,
    method: str = "GET",
    body: bytes | None = None,
    headers: dict[str, str] | None = None,
    timeout: float = WAIT,
) -> tuple[int, bytes, dict[str, str]]:
    """Blocking HTTP request (run it with asyncio.to_thread); returns status, body, headers.
    ``timeout`` bounds each wait on the socket (urllib's)."""
    port = app_or_port if isinstance(app_or_port, int) else app_or_port.port
    req = urllib.request.Request(
        f"http://127.0.0.1:{port}{path}", data=body, method=method, headers=headers or {}
    )
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, r.read(), dict(r.headers)
    except urllib.error.HTTPError as e:
        return e.code, e.read(), dict(e.headers)


async def ahttp(app_or_port: App | int, path: str, **kw: Any) -> tuple[int, bytes, dict[str, str]]:
    return await asyncio.to_thread(http, app_or_port, path, **kw)


async def until_closed(ws: ClientConnection) -> tuple[list[str | bytes], int | None]:
    """Every message until the server closes; and the close code."""
    got: list[str | bytes] = []
    try:
        async with asyncio.timeout(WAIT):
            while True:
                got.append(await ws.recv())
    except ConnectionClosed as exc:
        return got, exc.rcvd.code if exc.rcvd else None
    raise AssertionError("unreachable")


async def start_server(
    *args: str, env: dict[str, str] | None = None, listening: int = 1
) -> tuple[asyncio.subprocess.Process, int]:
    """``lipstream serve --port 0 ARGS`` in its own process group; returns it and its port
    once ``listening`` workers have printed their "listening on" line (``--workers N``: N).
    Stop it with :func:`harness.astop` in ``finally``; stderr stays a pipe (read it or
    not, it is closed with the group)."""
    p = await aspawn(
        *LIPSTREAM,
        "serve",
        "--port",
        "0",
        *args,
        stderr=asyncio.subprocess.PIPE,
        env={**os.environ, **(env or {})},
    )
    assert p.stderr is not None
    try:
        port = 0
        for _ in range(listening):
            m, _seen = await await_line(p.stderr, r"listening on http://[^ ]+:(\d+)", START)
            port = int(m.group(1))
        return p, port
    except BaseException:
        await astop(p)
        raise


async def run_cli(*args: str, **kw: Any) -> tuple[int, bytes | None, bytes | None]:
    """``lipstream ARGS`` to the end (bounded, in its own process group); ``kw`` as for
    ``asyncio.create_subprocess_exec`` (pipes)."""
    return await arun(*LIPSTREAM, *args, **kw)


def start_msg(**kw: Any) -> str:
    return json.dumps({"type": "start", "v": 1, "sample_rate": 16000, **kw})


async def open_publisher(app: App, **start: Any) -> ClientConnection:
    ws = await connect(ws_url(app, "/v1/publish"))
    await ws.send(start_msg(**start))
    first = json.loads(await ws.recv())
    assert first["type"] == "started", first
    return ws
