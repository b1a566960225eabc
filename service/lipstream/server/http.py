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
import dataclasses
import http
import json
import mimetypes
from collections.abc import Callable, Generator, Mapping
from pathlib import Path
from typing import Any, Final
from urllib.parse import parse_qs

from websockets.asyncio.server import ServerConnection
from websockets.datastructures import Headers
from websockets.exceptions import InvalidMessage, SecurityError
from websockets.http11 import Request, Response, parse_headers, parse_line
from websockets.protocol import State as WsState
from websockets.server import ServerProtocol

from lipstream.core import export, sets
from lipstream.core.analyze import AnalysisResult, analyze_samples
from lipstream.core.errors import InvalidInput
from lipstream.core.params import DEFAULT_FPS
from lipstream.core.protocol import (
    TUNING_FIELDS,
    ProtocolError,
    TuningValue,
    check_tuning,
    parse_tuning_value,
)
from lipstream.wavfile import read_wav

# --- a request parser that reads bodies -------------------------------------------------


@dataclasses.dataclass
class HttpRequest(Request):
    """A websockets :class:`Request` with the body of a POST (``b""`` otherwise)."""

    body: bytes = b""
    #: Content-Length was over the limit; the body was not read.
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
    read_exact: Callable[[int], Generator[None, None, bytes | bytearray]],
    max_body: int,
) -> Generator[None, None, HttpRequest]:
    """Generator-based coroutine (websockets' style) parsing one HTTP/1.1 request."""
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
    if length and method != "POST":
        raise ValueError("body on a non-POST request")
    if length > max_body:
        req.body_too_large = True
    elif length:
        req.body = bytes((yield from read_exact(length)))
    return req


class BodyServerProtocol(ServerProtocol):
    """websockets' server protocol, with :func:`parse_request` as the request parser."""

    max_body: int = 0

    def parse(self) -> Generator[None]:
        if self.state is WsState.CONNECTING:
            try:
                request = yield from parse_request(
                    self.reader.read_line,
                    self.reader.read_exact,
                    self.max_body,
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
        # Skip ServerProtocol.parse (its request parser); the frame parser is Protocol's.
        yield from super(ServerProtocol, self).parse()


def connection_class(max_message: int, max_body: int) -> type[ServerConnection]:
    """A ServerConnection subclass whose protocol reads POST bodies up to ``max_body``."""

    class Protocol(BodyServerProtocol):
        pass

    # A class attribute: the parser starts (and reads it) inside __init__.
    Protocol.max_body = max_body

    class Connection(ServerConnection):
        def __init__(self, protocol: ServerProtocol, *args: Any, **kwargs: Any) -> None:
            super().__init__(
                Protocol(max_size=max_message, logger=protocol.logger), *args, **kwargs
            )

    return Connection


# --- responses --------------------------------------------------------------------------


def response(
    conn: ServerConnection, status: int, body: bytes | str, content_type: str = "text/plain"
) -> Response:
    """An HTTP response with ``body`` and ``content_type`` (closes the connection)."""
    r = conn.respond(status, "")
    data = body.encode("utf-8") if isinstance(body, str) else body
    h = Headers(r.headers)
    del h["Content-Type"]
    del h["Content-Length"]
    h["Content-Type"] = content_type + (
        "; charset=utf-8" if content_type.startswith("text/") else ""
    )
    h["Content-Length"] = str(len(data))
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


_ANALYZE_PARAMS: Final = ("fps", "gender", "lookahead_ms", "filter", "format", "outputs")
#: Every query parameter /v1/analyze knows: its own and the tuning names of ``start``.
_ANALYZE_KNOWN: Final = _ANALYZE_PARAMS + TUNING_FIELDS


@dataclasses.dataclass(frozen=True, slots=True)
class AnalyzeQuery:
    fps: int = DEFAULT_FPS
    gender: str = "auto"
    lookahead_ms: float | None = None
    filter: str = "streaming"
    format: str = "json"
    #: Frame fields of the ``json`` and ``csv`` formats (``?outputs=key,viseme``).
    outputs: frozenset[str] = sets.DEFAULT_OUTPUTS
    #: Engine settings, as ``start.tuning`` (``?tau1=0.03&smoothing=9``).
    tuning: Mapping[str, TuningValue] = dataclasses.field(default_factory=dict)


def parse_analyze_query(query: str) -> AnalyzeQuery:
    """Query string → settings; InvalidInput naming the bad parameter or value.

    Tuning values are parsed as ``--set`` values are (numbers, ``true``/``false``, else
    strings); the engine checks their ranges when the analysis runs.
    """
    try:
        qs: Mapping[str, list[str]] = parse_qs(
            query, keep_blank_values=True, strict_parsing=False, max_num_fields=len(_ANALYZE_KNOWN)
        )
    except ValueError:
        raise InvalidInput("too many query parameters") from None
    unknown = sorted(set(qs) - set(_ANALYZE_KNOWN))
    if unknown:
        raise InvalidInput(f"unknown query parameter(s) {unknown!r}; known: {list(_ANALYZE_KNOWN)}")
    one: dict[str, str] = {}
    for k, vs in qs.items():
        if len(vs) != 1:
            raise InvalidInput(f"query parameter {k!r} given {len(vs)} times")
        one[k] = vs[0]
    q = AnalyzeQuery()
    if "fps" in one:
        try:
            q = dataclasses.replace(q, fps=int(one["fps"]))
        except ValueError:
            raise InvalidInput(f"fps={one['fps'][:40]!r} is not an integer") from None
    if "lookahead_ms" in one:
        try:
            q = dataclasses.replace(q, lookahead_ms=float(one["lookahead_ms"]))
        except ValueError:
            raise InvalidInput(
                f"lookahead_ms={one['lookahead_ms'][:40]!r} is not a number"
            ) from None
    if "outputs" in one:
        q = dataclasses.replace(q, outputs=sets.parse_outputs(one["outputs"].split(",")))
    try:
        tuning = check_tuning(
            {k: parse_tuning_value(v) for k, v in one.items() if k in TUNING_FIELDS},
            what="the query",
        )
    except ProtocolError as exc:
        raise InvalidInput(exc.message) from None
    q = dataclasses.replace(
        q,
        gender=one.get("gender", q.gender),
        filter=one.get("filter", q.filter),
        format=one.get("format", q.format),
        tuning=tuning,
    )
    if q.format not in EXPORTERS:
        raise InvalidInput(f"format={q.format[:40]!r} not in {tuple(sorted(EXPORTERS))}")
    return q


def run_analysis(body: bytes, q: AnalyzeQuery) -> tuple[str, bytes, float]:
    """CPU work of /v1/analyze (runs in a thread): (content type, body, audio seconds)."""
    samples, sr = read_wav(body)
    tuning: dict[str, Any] = dict(q.tuning)  # names checked: none is an argument's own
    result = analyze_samples(
        samples,
        sr,
        fps=q.fps,
        gender=q.gender,
        filter=q.filter,
        lookahead_ms=q.lookahead_ms,
        **tuning,
    )
    ctype, data = EXPORTERS[q.format](result, q.outputs)
    return ctype, data, samples.size / sr


# --- static files -----------------------------------------------------------------------


def static_file(root: Path, url_path: str) -> tuple[bytes, str] | None:
    """The file under ``root`` for ``url_path`` ("/" → index.html), or None.

    Paths that resolve outside ``root`` (``..``, symlinks) are not served.
    """
    rel = url_path.lstrip("/") or "index.html"
    try:
        target = (root / rel).resolve()
        base = root.resolve()
    except (OSError, RuntimeError, ValueError):
        return None
    if target.is_dir():
        target = target / "index.html"
    if base not in target.parents or not target.is_file():
        return None
    ctype = mimetypes.guess_type(target.name)[0] or "application/octet-stream"
    return target.read_bytes(), ctype


async def read_static(root: Path, url_path: str) -> tuple[bytes, str] | None:
    return await asyncio.to_thread(static_file, root, url_path)
