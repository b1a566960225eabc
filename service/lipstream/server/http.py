"""Plain HTTP on the WebSocket port: health, metrics, ``POST /v1/analyze``, static files.

The websockets server answers plain HTTP through its ``process_request`` hook, but its
request parser refuses request bodies. :class:`BodyServerProtocol` swaps in a parser
that also reads a ``Content-Length`` body (bounded) for ``POST``; everything else is
websockets' own handshake. Every response closes the connection (no keep-alive), which
is what websockets does for any non-upgrade response.

Routes (``PROTOCOL.md`` §HTTP):

    GET  /healthz       200 "ok" while the process runs
    GET  /readyz        200 JSON while accepting sessions; 503 while draining
    GET  /metrics       Prometheus text format
    POST /v1/analyze    WAV body → the ``lipstream analyze`` JSON (or ?format=...)
    GET  /<file>        static files from the static directory, if it exists ("/" → index.html)
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import http
import json
import logging
import mimetypes
from collections.abc import Awaitable, Callable, Generator, Iterator
from pathlib import Path
from typing import Any, Final, cast

from websockets.asyncio.server import ServerConnection
from websockets.datastructures import Headers
from websockets.exceptions import InvalidMessage, SecurityError
from websockets.http11 import Request, Response, parse_headers, parse_line
from websockets.protocol import State as WsState
from websockets.server import ServerProtocol

from lipstream.core import export
from lipstream.core.errors import InvalidInput
from lipstream.core.frames import AnalysisResult
from lipstream.core.settings import (
    SETTINGS_FIELDS,
    TUNING_FIELDS,
    StreamSettings,
    query_values,
)
from lipstream.files import FileAnalysis
from lipstream.wavfile import BadAudio

log = logging.getLogger("lipstream.server")

# --- a request parser that reads bodies -------------------------------------------------


#: Time kept, before ``http_timeout_s`` runs out, to answer /v1/analyze in.
RESPONSE_MARGIN_S: Final = 1.0
#: Body bytes handed to the analysis per block (≈ 2 s of 16 kHz s16le).
BODY_BLOCK: Final = 1 << 16
#: Body bytes buffered between the socket and the analysis before reading pauses.
BODY_HIGH_WATER: Final = 2 * BODY_BLOCK


class BodyIncomplete(Exception):
    """The client closed the connection before sending the whole body."""


class BodyStream:
    """A request body as it arrives: fed by the parser, read by the handler in blocks.

    Bounded: when more than :data:`BODY_HIGH_WATER` bytes wait unread, the parser
    pauses the transport (``pause``) until the reader catches up (``resume``), so TCP
    holds the rest of the body on the client's side.
    """

    def __init__(
        self,
        length: int,
        pause: Callable[[], None] = lambda: None,
        resume: Callable[[], None] = lambda: None,
    ) -> None:
        self.length = length
        self.received = 0
        self._blocks: collections.deque[bytes] = collections.deque()
        self._buffered = 0
        self._paused = False
        self._pause, self._resume = pause, resume
        self._ready = asyncio.Event()
        self._failed = False
        self._discarding = False

    # parser side
    def feed(self, block: bytes) -> None:
        self.received += len(block)
        if self._discarding:
            self._ready.set()
            return
        self._blocks.append(block)
        self._buffered += len(block)
        self._ready.set()
        if self._buffered > BODY_HIGH_WATER and not self._paused:
            self._paused = True
            self._pause()

    def fail(self) -> None:
        self._failed = True
        self._ready.set()

    @property
    def done(self) -> bool:
        """The whole body arrived, or never will."""
        return self.received >= self.length or self._failed

    async def discard(self) -> None:
        """Drop the rest of the body as it arrives (nothing is kept) until it is all in.

        Answering before the body is read, then closing, makes the client's kernel see
        a reset while it still sends, and it may lose the answer; so refusals read the
        rest first (callers bound the wait)."""
        self._discarding = True
        self._blocks.clear()
        self._buffered = 0
        if self._paused:
            self._paused = False
            self._resume()
        while not self.done:
            self._ready.clear()
            await self._ready.wait()

    # handler side
    async def read(self) -> bytes:
        """The next block; ``b""`` once the whole body was read. Raises BodyIncomplete."""
        while not self._blocks:
            if self.received >= self.length:
                return b""
            if self._failed:
                raise BodyIncomplete(f"body ended after {self.received} of {self.length} bytes")
            self._ready.clear()
            await self._ready.wait()
        block = self._blocks.popleft()
        self._buffered -= len(block)
        if self._paused and self._buffered <= BODY_HIGH_WATER // 2:
            self._paused = False
            self._resume()
        return block


@dataclasses.dataclass
class HttpRequest(Request):
    """A websockets :class:`Request` with the body of a POST, streamed (None otherwise).

    The request is handed on as soon as its headers are in; the body follows in
    ``stream`` while the handler runs, so nothing is buffered whole.
    """

    stream: BodyStream | None = None
    #: Content-Length was over the limit; the body is not read.
    body_too_large: bool = False


class LengthRequired(ValueError):
    """A request body in a transfer coding (chunked): answered 411, not parsed."""


def error_body_response(proto: ServerProtocol, status: http.HTTPStatus, message: str) -> Response:
    """A JSON ``{"error": ...}`` response built on the sans-I/O protocol (no connection yet)."""
    body = json.dumps({"error": {"code": "length_required", "message": message}}).encode()
    resp = proto.reject(status, "")
    for name in ("Content-Type", "Content-Length"):
        del resp.headers[name]
    resp.headers["Content-Type"] = "application/json"
    resp.headers["Content-Length"] = str(len(body))
    return dataclasses.replace(resp, body=body)


def parse_request(
    read_line: Callable[[int, type[Exception]], Generator[None, None, bytes | bytearray]],
    max_body: int,
    new_stream: Callable[[int], BodyStream] = BodyStream,
) -> Generator[None, None, HttpRequest]:
    """Generator-based coroutine (websockets' style) parsing one request's head.

    A POST with a body gets a :class:`BodyStream` of its ``Content-Length``; the caller
    then feeds it with :func:`read_body`.
    """
    request_line = yield from parse_line(read_line, SecurityError)
    raw_method, raw_path, raw_protocol = request_line.split(b" ", 2)
    if raw_protocol not in (b"HTTP/1.1", b"HTTP/1.0"):
        raise ValueError("unsupported HTTP version")
    method = raw_method.decode("ascii")
    path = raw_path.decode("ascii")
    headers = yield from parse_headers(read_line)
    if "Transfer-Encoding" in headers:
        raise LengthRequired("Transfer-Encoding is not supported: send Content-Length")
    lengths = set(headers.get_all("Content-Length"))
    if len(lengths) > 1:
        raise ValueError("conflicting Content-Length headers")
    length = int(lengths.pop()) if lengths else 0
    if length < 0:
        raise ValueError("negative Content-Length")
    req = HttpRequest(path, headers, method, raw_protocol.decode("ascii"))
    if length and method not in ("POST", "PATCH"):
        # PATCH: a WHIP client's trickle ICE, answered 405 (its body is read and dropped).
        raise ValueError("body on a request that is not POST or PATCH")
    if length > max_body:
        req.body_too_large = True
    elif length:
        req.stream = new_stream(length)
    return req


def read_body(
    read_exact: Callable[[int], Generator[None, None, bytes | bytearray]], stream: BodyStream
) -> Generator[None]:
    """Feed ``stream`` with the body, block by block (EOF first: ``stream.fail()``)."""
    try:
        while stream.received < stream.length:
            n = min(BODY_BLOCK, stream.length - stream.received)
            stream.feed(bytes((yield from read_exact(n))))
    except EOFError:
        stream.fail()


class WrittenResponse(Response):
    """A response whose head and body are on the wire already (:meth:`Analyzer.handle`
    streams its body): websockets treats it as any response (logs it, closes the
    connection), but :class:`BodyServerProtocol` does not send it again."""


class BodyServerProtocol(ServerProtocol):
    """websockets' server protocol, with :func:`parse_request` as the request parser."""

    max_body: int = 0
    #: (pause_reading, resume_reading) of the transport, once connected
    flow: tuple[Callable[[], None], Callable[[], None]] | None = None

    def _new_stream(self, length: int) -> BodyStream:
        def pause() -> None:
            if self.flow is not None:
                self.flow[0]()

        def resume() -> None:
            if self.flow is not None:
                self.flow[1]()

        return BodyStream(length, pause, resume)

    def send_response(self, response: Response) -> None:
        n = len(self.writes)
        super().send_response(response)
        if isinstance(response, WrittenResponse):
            del self.writes[n]  # the response's bytes; the end of file after them stays

    def parse(self) -> Generator[None]:
        if self.state is WsState.CONNECTING:
            try:
                request = yield from parse_request(
                    self.reader.read_line, self.max_body, self._new_stream
                )
            except LengthRequired as exc:
                # A well-formed request we do not serve: say so, then close.
                self.send_response(
                    error_body_response(self, http.HTTPStatus.LENGTH_REQUIRED, str(exc))
                )
                self.parser = self.discard()
                next(self.parser)
                yield
            except Exception as exc:
                # As websockets does: no response to garbage, just close.
                self.handshake_exc = InvalidMessage("did not receive a valid HTTP request")
                self.handshake_exc.__cause__ = exc
                self.send_eof()
                self.parser = self.discard()
                next(self.parser)
                yield
            self.events.append(request)
            if request.stream is not None:
                # The handler runs while the body arrives (the event is delivered when
                # this generator next waits for data); after the body, nothing is read:
                # every HTTP response closes the connection.
                yield from read_body(self.reader.read_exact, request.stream)
                while not (yield from self.reader.at_eof()):
                    self.reader.discard()
                while True:
                    yield
        # Skip ServerProtocol.parse (its request parser); the frame parser is Protocol's.
        yield from super(ServerProtocol, self).parse()


def connection_class(max_message: int, max_body: int) -> type[ServerConnection]:
    """A ServerConnection subclass whose protocol streams POST bodies up to ``max_body``."""

    class Protocol(BodyServerProtocol):
        pass

    # A class attribute: the parser starts (and reads it) inside __init__.
    Protocol.max_body = max_body

    class Connection(ServerConnection):
        def __init__(self, protocol: ServerProtocol, *args: Any, **kwargs: Any) -> None:
            super().__init__(
                Protocol(max_size=max_message, logger=protocol.logger), *args, **kwargs
            )

        def connection_made(self, transport: asyncio.BaseTransport) -> None:
            super().connection_made(transport)
            #: when the connection opened (the start of /v1/analyze's time budget)
            self.opened_at = self.loop.time()
            # Duck-typed: uvloop's transports have these methods but do not derive from
            # asyncio.Transport (an isinstance check fails every connection under uvloop).
            t = cast(asyncio.Transport, transport)
            assert isinstance(self.protocol, BodyServerProtocol)
            self.protocol.flow = (t.pause_reading, t.resume_reading)

        def connection_lost(self, exc: Exception | None) -> None:
            # BodyServerProtocol.parse stops at the client's end of file without closing
            # the protocol (a client that half-closes is still owed its response), and
            # websockets requires it closed once the connection is gone (an assertion
            # failed, logged as an asyncio callback error, when a client went away
            # while its analysis ran or its response was sent).
            self.protocol.receive_eof()
            if self.protocol.state is WsState.CONNECTING:
                self.protocol.state = WsState.CLOSED
            super().connection_lost(exc)

    return Connection


# --- responses --------------------------------------------------------------------------


#: The ``Server`` header of every response (websockets adds it: ``serve(server_header=)``).
SERVER_HEADER: Final = "lipstream"


def response(
    conn: ServerConnection,
    status: int,
    body: bytes | str,
    content_type: str = "text/plain",
    length: int | None = None,
) -> Response:
    """An HTTP response with ``body`` and ``content_type`` (closes the connection).

    ``length``: the Content-Length of a body sent apart (``body`` is then ``b""``)."""
    r = conn.respond(status, "")
    data = body.encode("utf-8") if isinstance(body, str) else body
    h = Headers(r.headers)
    del h["Content-Type"]
    del h["Content-Length"]
    h["Content-Type"] = content_type + (
        "; charset=utf-8" if content_type.startswith("text/") else ""
    )
    h["Content-Length"] = str(len(data) if length is None else length)
    return dataclasses.replace(r, headers=h, body=data)


def json_response(conn: ServerConnection, status: int, obj: Any) -> Response:
    return response(conn, status, json.dumps(obj, separators=(",", ":")), "application/json")


def error_response(conn: ServerConnection, status: int, code: str, message: str) -> Response:
    """``{"error": {"code": ..., "message": ...}}``; the message names the bad value."""
    return json_response(conn, status, {"error": {"code": code, "message": message}})


# --- /v1/analyze ------------------------------------------------------------------------

#: A format writer: (the analysis, the frame fields asked for) → (content type, body).
#: Export formats plug in here.
Exporter = Callable[[AnalysisResult, frozenset[str]], tuple[str, bytes]]


def _exporter(fmt: str) -> Exporter:
    """A writer for one of :data:`lipstream.core.export.FORMATS` (the CLI's ``--format``)."""

    def write(result: AnalysisResult, outputs: frozenset[str]) -> tuple[str, bytes]:
        text, media_type = export.render(result.to_json(), fmt, None, outputs=outputs)
        return media_type, text.encode("utf-8")

    return write


#: ``?format=`` name → writer, one per :data:`lipstream.core.export.FORMATS`.
EXPORTERS: dict[str, Exporter] = {fmt: _exporter(fmt) for fmt in export.FORMATS}


#: /v1/analyze's own query parameters, besides the settings'.
_ANALYZE_OWN: Final = ("format", "token")
#: Every query parameter /v1/analyze knows: the settings' fields (as in ``start``), its
#: own, and the tuning names of ``start``, each a parameter of its own.
_ANALYZE_KNOWN: Final = (
    *(f for f in SETTINGS_FIELDS if f != "tuning"),
    *_ANALYZE_OWN,
    *TUNING_FIELDS,
)


@dataclasses.dataclass(frozen=True, slots=True)
class AnalyzeQuery:
    #: The stream's settings (``?fps=30&outputs=key,viseme&tau1=0.03``), read as
    #: ``/v1/whip`` reads them: :meth:`StreamSettings.from_query`.
    settings: StreamSettings = dataclasses.field(default_factory=StreamSettings)
    format: str = "json"
    #: Auth token (``?token=``, for browsers; others send ``Authorization: Bearer``).
    token: str | None = None

    @property
    def outputs(self) -> frozenset[str]:
        """Frame fields of the ``json`` and ``csv`` formats (``?outputs=key,viseme``)."""
        return self.settings.output_set


def parse_analyze_query(query: str) -> AnalyzeQuery:
    """Query string → settings; InvalidInput naming the bad parameter or value.

    Values are parsed as ``--set`` values are (numbers, ``true``/``false``, else
    strings); the engine checks them when the analysis is set up.
    """
    one = query_values(query, _ANALYZE_KNOWN)
    q = AnalyzeQuery(
        settings=StreamSettings.from_query(one),
        format=one.get("format", "json"),
        token=one.get("token"),
    )
    if q.format not in EXPORTERS:
        raise InvalidInput(f"format={q.format[:40]!r} not in {tuple(sorted(EXPORTERS))}")
    return q


class Analyzer:
    """``POST /v1/analyze``: admission, the body streamed through the engine, a deadline.

    * At most ``max_concurrent`` requests are admitted, counted when the headers arrive
      (before any body byte is read); others get 503 ``capacity`` at once.
    * The body is read in blocks (:class:`BodyStream`) and each block goes through one
      :class:`~lipstream.files.FileAnalysis` in a worker thread: memory is one
      block plus one engine session and its frames (42 bytes each, a
      :class:`~lipstream.core.frames.FrameTrack`), whatever the file's length.
    * The response (the formats of :mod:`lipstream.core.export`) is made twice, a
      chunk of frames at a time: once to count its Content-Length, then again as it
      is written on the socket (:func:`_send`), so it is never held whole. The cue
      formats (Rhubarb's, Moho's, After Effects') are made whole, from a small dict a
      frame; a format plugged into :data:`EXPORTERS` is made whole, as before.
    * The work stops at the deadline (``timeout_s`` after the connection opened, minus
      :data:`RESPONSE_MARGIN_S` to answer in): no block is started after it, the
      client gets 503 ``timeout``, and the admission slot is released only when the
      block running in its thread has returned, so no more than ``max_concurrent``
      analyses ever run.
    """

    def __init__(
        self,
        max_concurrent: int,
        timeout_s: float,
        on_done: Callable[[int], None] = lambda status: None,
        on_audio: Callable[[float], None] = lambda seconds: None,
    ) -> None:
        self.max_concurrent = max_concurrent
        self.timeout_s = timeout_s
        #: admitted requests whose work (thread included) has not finished
        self.running = 0
        self._on_done, self._on_audio = on_done, on_audio

    def _budget(self, conn: ServerConnection) -> float:
        """The loop time by which the response must be ready."""
        loop = asyncio.get_running_loop()
        opened = getattr(conn, "opened_at", None) or loop.time()
        margin = min(RESPONSE_MARGIN_S, 0.2 * self.timeout_s)
        return float(opened) + self.timeout_s - margin

    async def _error(
        self,
        conn: ServerConnection,
        status: int,
        code: str,
        message: str,
        stream: BodyStream | None = None,
    ) -> Response:
        if stream is not None and not stream.done:
            loop = asyncio.get_running_loop()
            # Read (and drop) the rest of the body, within the time left, so that the
            # client gets to read the answer.
            left = self._budget(conn) + min(RESPONSE_MARGIN_S, 0.2 * self.timeout_s) / 2
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout_at(max(left, loop.time())):
                    await stream.discard()
        self._on_done(status)
        return error_response(conn, status, code, message)

    async def refuse(
        self, conn: ServerConnection, request: Request, status: int, code: str, message: str
    ) -> Response:
        """An error answer to a request refused before its analysis (the body is drained)."""
        stream = getattr(request, "stream", None)
        return await self._error(
            conn, status, code, message, stream if isinstance(stream, BodyStream) else None
        )

    async def handle(self, conn: ServerConnection, request: Request, q: AnalyzeQuery) -> Response:
        stream = getattr(request, "stream", None)
        if not isinstance(stream, BodyStream):
            return await self._error(conn, 400, "bad_audio", "empty body; POST a WAV file")
        try:
            fa = FileAnalysis(
                "request body",
                q.settings,
                # a format plugged in with register_format gets the analyze JSON's frames
                format=q.format if q.format in export.FORMATS else export.DEFAULT_FORMAT,
            )
        except InvalidInput as exc:
            return await self._error(conn, 400, "bad_settings", str(exc), stream)
        if self.running >= self.max_concurrent:
            return await self._error(
                conn,
                503,
                "capacity",
                f"max_analyze_concurrent={self.max_concurrent} analyses running; retry later",
                stream,
            )
        self.running += 1
        loop = asyncio.get_running_loop()
        pending: asyncio.Future[Any] | None = None

        def release(_: object = None) -> None:
            self.running -= 1

        async def run(fn: Callable[..., Any], *args: Any) -> Any:
            nonlocal pending
            pending = loop.run_in_executor(None, fn, *args)
            return await asyncio.shield(pending)

        data: bytes | None = None
        written: WrittenResponse | None = None
        try:
            async with asyncio.timeout_at(self._budget(conn)):
                counted = 0
                while block := await stream.read():
                    await run(fa.push, block)
                    if fa.samples > counted and fa.reader.sample_rate:
                        # Counted as it is analysed (the metric shows work, not results).
                        self._on_audio((fa.samples - counted) / fa.reader.sample_rate)
                        counted = fa.samples
                result = await run(fa.finish)
                if q.format in export.FORMATS:
                    # Made once to count its bytes (the Content-Length), then again as
                    # it is sent: the same pieces, never all of them at once.
                    length = await run(_length, fa.chunks(result))
                else:
                    ctype, data = await run(EXPORTERS[q.format], result, q.outputs)
            if data is None:
                head = response(conn, 200, b"", fa.media_type, length)
                self._on_done(200)  # counted as its head goes out (the status is sent)
                written = await _send(conn, head, fa.chunks(result), length, run)
        except TimeoutError:
            message = (
                f"the analysis did not finish within http_timeout_s={self.timeout_s:g}"
                f" ({stream.received} of {stream.length} body bytes received); "
                "send a shorter file or retry later"
            )
            return await self._error(conn, 503, "timeout", message, stream)
        except BodyIncomplete as exc:
            return await self._error(conn, 400, "bad_audio", str(exc))
        except BadAudio as exc:
            return await self._error(conn, 400, "bad_audio", str(exc), stream)
        except InvalidInput as exc:
            return await self._error(conn, 400, "bad_settings", str(exc), stream)
        finally:
            if pending is not None and not pending.done():
                pending.add_done_callback(release)  # its thread is still in one step
            else:
                release()
        if data is not None:
            self._on_done(200)
            return response(conn, 200, data, ctype)
        assert written is not None
        return written


def _length(chunks: Iterator[bytes]) -> int:
    return sum(map(len, chunks))


async def _send(
    conn: ServerConnection,
    head: Response,
    chunks: Iterator[bytes],
    length: int,
    run: Callable[..., Awaitable[Any]],
) -> WrittenResponse:
    """Write ``head`` (plus the Server header) and ``chunks`` on ``conn``'s transport,
    each piece made by ``run`` (a worker thread) while the last one is sent, and
    waiting while the transport's buffer is full (websockets' write_limit), so about
    one piece is held at a time. Stops early, quietly, if the client goes away.

    The caller's deadline holds: the whole exchange is bounded by websockets'
    ``open_timeout`` (``http_timeout_s``), after which the connection is aborted and
    the client sees fewer bytes than the Content-Length said.
    """
    transport = conn.transport
    wire = dataclasses.replace(head, headers=Headers(head.headers))
    wire.headers["Server"] = SERVER_HEADER
    transport.write(wire.serialize())
    sent = 0
    try:
        while (piece := await run(next, chunks, None)) is not None:
            if transport.is_closing():
                # The client went away (or closed its side, which asyncio takes as
                # the end: such a client never got an analysis answered).
                break
            transport.write(piece)
            sent += len(piece)
            await conn.drain()
        else:
            if sent != length:
                raise AssertionError(f"sent {sent} bytes, not the Content-Length {length}")
    except OSError:
        pass  # the client went away while its response was sent (a reset)
    except Exception:
        # Our mistake, after the head went out: no error response can follow it.
        log.error("sending the /v1/analyze response failed", exc_info=True)
        transport.abort()
    return WrittenResponse(head.status_code, head.reason_phrase, head.headers)


# --- static files -----------------------------------------------------------------------


def static_file(root: Path, url_path: str) -> tuple[bytes, str] | None:
    """The file under ``root`` for ``url_path`` ("/" → index.html), or None.

    Paths that resolve outside ``root`` (``..``, symlinks) are not served; neither are
    paths the file system refuses (too long, a NUL byte, not readable): all are None,
    i.e. 404, never an error.
    """
    rel = url_path.lstrip("/") or "index.html"
    try:
        target = (root / rel).resolve()
        base = root.resolve()
        if target.is_dir():
            target = target / "index.html"
        if base not in target.parents or not target.is_file():
            return None
        data = target.read_bytes()
    except (OSError, RuntimeError, ValueError):
        return None
    ctype = mimetypes.guess_type(target.name)[0] or "application/octet-stream"
    return data, ctype


async def read_static(root: Path, url_path: str) -> tuple[bytes, str] | None:
    return await asyncio.to_thread(static_file, root, url_path)
