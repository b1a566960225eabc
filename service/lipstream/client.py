"""The reference Python client of the lipstream service (async, on websockets).

    result = await stream_file("ws://127.0.0.1:8765", "speech.wav", realtime=True)
    json.dump(result.analyze_json(), open("out.json", "w"))   # same JSON as `lipstream analyze`

    async for message in subscribe("ws://127.0.0.1:8765", room="stage-1"):
        ...   # Started / Mouth / Dropped / Ended messages of the room

``PROTOCOL.md`` describes the messages; this client speaks exactly that.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections.abc import AsyncIterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlencode, urlsplit, urlunsplit

import numpy as np
import numpy.typing as npt
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from lipstream.core.errors import LipstreamError
from lipstream.core.frames import AnalysisResult
from lipstream.core.params import DEFAULT_FPS
from lipstream.core.protocol import (
    DEFAULT_OUTPUTS,
    Dropped,
    End,
    Ended,
    Error,
    Mouth,
    Mouths,
    ProtocolError,
    ServerMessage,
    Start,
    Started,
    TuningValue,
    decode_server,
    encode_json,
)
from lipstream.core.settings import StreamSettings
from lipstream.wavfile import read_wav

#: Default audio per message: 100 ms at 16 kHz.
DEFAULT_CHUNK_SAMPLES = 1600


def to_wire(samples: npt.NDArray[np.generic]) -> tuple[str, bytes]:
    """Samples → (encoding, PCM bytes) that the server decodes to exactly ``samples``.

    int16 arrays, and float arrays that are exact int16 values / 32768 (what
    :func:`lipstream.wavfile.read_wav` returns for 16-bit WAVs), go as ``s16le``;
    other floats go as ``f32le`` (exact for float32 WAVs; 24/32-bit PCM loses the bits
    below float32 precision).
    """
    x = np.asarray(samples)
    if x.ndim != 1:
        raise ValueError(f"samples must be 1-D (mono), got shape {x.shape}")
    if x.dtype == np.int16:
        return "s16le", x.astype("<i2").tobytes()
    if x.dtype.kind != "f":
        raise ValueError(f"samples dtype={x.dtype} must be int16 or float")
    scaled = x.astype(np.float64) * 32768.0
    if x.size == 0 or (
        np.all(np.isfinite(scaled))
        and np.all(scaled == np.round(scaled))
        and scaled.min() >= -32768
        and scaled.max() <= 32767
    ):
        return "s16le", scaled.astype("<i2").tobytes()
    return "f32le", x.astype("<f4").tobytes()


class ClientError(LipstreamError):
    """The server refused or ended the session with an error (``code`` from PROTOCOL.md).

    ``status`` is the HTTP status when the server refused the WebSocket handshake
    (PROTOCOL.md §Refusals before the WebSocket opens), None for an in-band ``error``."""

    def __init__(
        self,
        code: str,
        message: str,
        close_code: int | None = None,
        *,
        status: int | None = None,
    ) -> None:
        shown = f"{code}: {message}" if status is None else f"HTTP {status} {code}: {message}"
        super().__init__(shown)
        self.code = code
        self.message = message
        self.close_code = close_code
        self.status = status


def refusal(exc: InvalidStatus) -> ClientError:
    """A refused handshake (HTTP status + ``{"error": {"code", "message"}}`` body) → the
    :class:`ClientError` naming the server's reason (the status alone if the body is not
    that JSON: a proxy's page, say)."""
    r = exc.response
    try:
        err = json.loads(r.body)["error"]
        code, message = str(err["code"]), str(err["message"])
    except (ValueError, TypeError, KeyError):
        code, message = "refused", (r.reason_phrase or "no reason given")
    return ClientError(code, message[:300], status=r.status_code)


async def _connect(url: str, **kw: Any) -> ClientConnection:
    """websockets' ``connect``, with a refused handshake raised as :func:`refusal`."""
    try:
        return await connect(url, **kw)
    except InvalidStatus as exc:
        raise refusal(exc) from None


@dataclass
class StreamResult:
    """Everything the server sent for one published stream."""

    start: Start
    started: Started
    frames: list[Mouth] = field(default_factory=list)
    ended: Ended | None = None
    n_samples: int = 0

    def analyze_json(self) -> dict[str, Any]:
        """The ``lipstream analyze`` JSON of this stream (identical for the same settings)."""
        params = self.start.settings.params(self.start.sample_rate)
        doc = AnalysisResult([], params, self.started.latency_ms, self.n_samples).to_json()
        doc["frames"] = [m.frame_dict() for m in self.frames]
        return doc


def endpoint(url: str, path: str, query: dict[str, str | None]) -> str:
    """``ws://host:port`` (or with a path) → the endpoint URL with its query."""
    u = urlsplit(url)
    p = u.path if u.path not in ("", "/") else path
    q = urlencode({k: v for k, v in query.items() if v is not None})
    return urlunsplit((u.scheme, u.netloc, p, q, ""))


def _decode(data: str | bytes) -> ServerMessage:
    try:
        return decode_server(data)
    except ProtocolError as exc:
        raise ClientError("malformed", f"server sent an invalid message: {exc.message}") from None


async def stream_samples(
    url: str,
    samples: npt.NDArray[np.generic],
    sample_rate: int,
    settings: StreamSettings | None = None,
    *,
    fps: int = DEFAULT_FPS,
    gender: str = "auto",
    filter: str = "streaming",
    lookahead_ms: float | None = None,
    outputs: Sequence[str] = DEFAULT_OUTPUTS,
    format: str = "msgpack",
    tuning: Mapping[str, TuningValue] | None = None,
    chunk_samples: int = DEFAULT_CHUNK_SAMPLES,
    mouths: bool = False,
    realtime: bool = False,
    room: str | None = None,
    token: str | None = None,
    open_timeout: float = 10.0,
) -> StreamResult:
    """Publish mono ``samples`` (see :func:`to_wire`) with ``settings`` (or the settings'
    fields as keywords: ``fps=``, ``tuning=``, ...) and collect every frame.

    Sends and receives concurrently (a client that only reads at the end would stall
    the server's sends and thus its own). With ``realtime`` the chunks are paced at
    the audio's own rate, like a microphone. Raises :class:`ClientError` on an
    ``error`` message or an unexpected close. ``tuning`` is sent as ``start.tuning``
    (engine settings such as ``{"tau1": 0.03}``; the server echoes the effective ones in
    ``started.tuning``). ``mouths`` asks for one ``mouths`` message per audio message
    instead of one ``mouth`` per frame (PROTOCOL.md §Mouths); the frames collected are
    the same either way.
    """
    if chunk_samples < 1:
        raise ValueError(f"chunk_samples={chunk_samples!r} must be >= 1")
    encoding, pcm = to_wire(samples)
    if settings is None:
        settings = StreamSettings(
            fps=fps,
            gender=gender,
            filter=filter,
            lookahead_ms=lookahead_ms,
            outputs=tuple(outputs),
            tuning=dict(tuning or {}),
        )
    start = Start(sample_rate, encoding, settings, format=format, mouths=mouths)
    width = 2 if start.encoding == "s16le" else 4
    step = chunk_samples * width
    async with await _connect(
        endpoint(url, "/v1/publish", {"room": room, "token": token}),
        open_timeout=open_timeout,
        max_size=1 << 22,
        compression=None,
    ) as ws:
        await ws.send(encode_json(start))
        first = _decode(await ws.recv())
        if isinstance(first, Error):
            raise ClientError(first.code.value, first.message, ws.close_code)
        if not isinstance(first, Started):
            raise ClientError("malformed", f"expected 'started', got {type(first).__name__}")
        result = StreamResult(start, first, n_samples=len(samples))

        async def send() -> None:
            t0 = time.monotonic()
            for i, off in enumerate(range(0, len(pcm), step)):
                if realtime:
                    due = t0 + i * chunk_samples / sample_rate
                    await asyncio.sleep(max(0.0, due - time.monotonic()))
                await ws.send(pcm[off : off + step])
            await ws.send(encode_json(End()))

        sender = asyncio.create_task(send())
        try:
            await _collect(ws, result)
        finally:
            if not sender.done():
                sender.cancel()
            with _suppress_closed():
                await sender
        return result


def _suppress_closed() -> contextlib.suppress:
    return contextlib.suppress(ConnectionClosed, asyncio.CancelledError)


async def _collect(ws: ClientConnection, result: StreamResult) -> None:
    while True:
        try:
            data = await ws.recv()
        except ConnectionClosed:
            raise ClientError(
                "closed", f"connection closed before 'ended' (code {ws.close_code})", ws.close_code
            ) from None
        m = _decode(data)
        if isinstance(m, Mouth):
            result.frames.append(m)
        elif isinstance(m, Mouths):
            result.frames.extend(m.frames)
        elif isinstance(m, Ended):
            result.ended = m
            return
        elif isinstance(m, Error):
            with _suppress_closed():
                await ws.wait_closed()
            raise ClientError(m.code.value, m.message, ws.close_code)


async def stream_file(url: str, path: str | Path, **kw: Any) -> StreamResult:
    """Publish a WAV file, read as ``lipstream analyze`` reads it: see :func:`stream_samples`."""
    samples, sr = read_wav(Path(path))
    return await stream_samples(url, samples, sr, **kw)


async def subscribe(
    url: str,
    room: str,
    *,
    format: str = "msgpack",
    token: str | None = None,
    open_timeout: float = 10.0,
    subscribed: bool = False,
) -> AsyncIterator[ServerMessage]:
    """Yield the room's messages (Started, Mouth, Dropped, Ended) until the server closes.

    The first message, ``subscribed``, is consumed here, or yielded first with
    ``subscribed=True``. Raises :class:`ClientError` on an ``error`` message or a
    refused handshake (its ``status`` and the server's reason).
    """
    async with await _connect(
        endpoint(url, "/v1/subscribe", {"room": room, "format": format, "token": token}),
        open_timeout=open_timeout,
        compression=None,
    ) as ws:
        first = _decode(await ws.recv())
        if isinstance(first, Error):
            raise ClientError(first.code.value, first.message, ws.close_code)
        if subscribed:
            yield first
        while True:
            try:
                data = await ws.recv()
            except ConnectionClosed:
                return
            m = _decode(data)
            if isinstance(m, Error):
                raise ClientError(m.code.value, m.message, ws.close_code)
            yield m


__all__ = [
    "ClientError",
    "Dropped",
    "StreamResult",
    "endpoint",
    "stream_file",
    "stream_samples",
    "subscribe",
]
