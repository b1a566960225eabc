"""The lipstream server: WebSocket publish/subscribe streams plus HTTP routes on one port.

Theory of operation
-------------------
One :class:`App` per process. ``start()`` opens the broker and the websockets server,
then imports in a thread what only some sessions use (aiortc and PyAV: WHIP and Opus;
:func:`later_modules`), so that listening does not wait for them and a first WHIP offer
waits at most for the rest of that import (:meth:`App.loaded`); ``shutdown()`` drains it.
Every connection goes through ``_process_request`` first (plain HTTP routes, auth, route
parsing) and, if it is a WebSocket upgrade to ``/v1/publish`` or ``/v1/subscribe``, on to
``_handler``.

A publisher's protocol state lives in a sans-I/O
:class:`~lipstream.core.protocol.PublishProtocol`; the handler here only moves
messages between the socket, that object and the broker, and applies what needs a
clock: the idle timeout and the real-time gate (live audio may not run ahead of the
wall clock by more than ``limits.realtime_burst_s`` at ``limits.realtime_ratio`` ×
real time; beyond that the handler stops reading, so TCP pushes back on the client).

Server states (``ServerState``)::

    STARTING --start()--> SERVING --shutdown()--> DRAINING --> STOPPED

Shutdown (SIGTERM): refuse new sessions (503; ``/readyz`` answers 503); tell every
publisher to flush its session's last frames, send ``ended`` and close with 1001; then
let subscribers send what is queued and close with 1001; stop listening; whatever is
still open at ``server.drain_timeout_s`` is aborted.

Errors: client mistakes become an ``error`` message plus a close code (see
``PROTOCOL.md`` §Errors). Our own bugs are logged with a traceback, counted as
``internal`` and the client gets only ``{"code": "internal"}`` and 1011.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import enum
import importlib
import logging
import os
import secrets
import socket
import time
from collections.abc import AsyncIterator, Awaitable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final
from urllib.parse import parse_qs, urlsplit

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from lipstream.config import Config
from lipstream.core.errors import InvalidInput
from lipstream.core.protocol import (
    FORMATS,
    AudioDecoder,
    Ended,
    EndReason,
    Error,
    ErrorCode,
    Mouth,
    Mouths,
    PublishProtocol,
    ServerMessage,
    SessionFactory,
    Staged,
    Start,
    Started,
    State,
    Subscribed,
    close_code,
    default_session_factory,
    encode,
    encode_json,
)
from lipstream.server import auth, http
from lipstream.server.batching import AnalysisBatcher
from lipstream.server.broker import Broker, make_broker
from lipstream.server.interrupt import Reason, Waker
from lipstream.server.metrics import Metrics
from lipstream.server.rooms import Hub, Subscription

if TYPE_CHECKING:
    from lipstream.server.whip import WhipIngest

log = logging.getLogger("lipstream.server")


class _WebsocketsLog(logging.LoggerAdapter):  # type: ignore[type-arg]
    """websockets' server logger with its per-connection lines at debug.

    websockets logs "connection open" and "connection closed" for every WebSocket and
    "HTTP response sent" for every plain HTTP answer (static files, ``/healthz``
    probes, ``/metrics`` scrapes) at info: most of a server's log, saying nothing an
    operator acts on. The sessions log their own start and end at info
    (:meth:`App._publish`); refused handshakes ("connection rejected") and everything
    else keep websockets' levels."""

    DEMOTED: Final = ("connection open", "connection closed", "HTTP response sent (%d %s)")

    def log(self, level: int, msg: object, *args: Any, **kwargs: Any) -> None:
        if level == logging.INFO and msg in self.DEMOTED:
            level = logging.DEBUG
        kwargs.setdefault("stacklevel", 2)  # the line in websockets, not this one
        super().log(level, msg, *args, **kwargs)


#: How often the event loop's lateness is sampled (lipstream_event_loop_lag_seconds).
LOOP_LAG_PERIOD_S = 0.1
#: Kernel send buffer of a subscriber's socket (SO_SNDBUF; Linux doubles it). Left to
#: autotuning it grows to megabytes on loopback (tcp_wmem), which hides a stuck
#: subscriber for minutes of mouth states; this bounds it to a few seconds of the
#: largest stream (all outputs, JSON: about 25 KB/s) before its queue drops the oldest.
SUBSCRIBER_SNDBUF = 64 * 1024

PUBLISH_PATH: Final = "/v1/publish"
#: WHIP ingest (server/whip.py; the path is repeated there, which imports aiortc).
WHIP_PATH: Final = "/v1/whip"
SUBSCRIBE_PATH: Final = "/v1/subscribe"
#: Room names (auth.ROOM_RE): short, and safe as Redis channel suffixes and in logs.
ROOM_RE: Final = auth.ROOM_RE


def _opus_decoder(start: Start) -> AudioDecoder:
    """``"encoding": "opus"``: libopus through PyAV, imported by the first Opus stream."""
    from lipstream.server.opus import make_decoder

    return make_decoder(start)


#: The coded encodings' decoders, given to every publisher's protocol.
DECODERS: Final = {"opus": _opus_decoder}


def later_modules(config: Config) -> tuple[str, ...]:
    """What :meth:`App.start` imports in a thread once the server listens: the modules a
    first session of some kind would otherwise wait for. PyAV for Opus (a WebSocket
    ``"encoding": "opus"`` stream, and WHIP's audio), aiortc for WHIP (together about half a
    second of imports, more on a busy machine), PyJWT for tokens."""
    names = ["lipstream.server.opus"]
    if config.webrtc.enabled:
        names.append("lipstream.server.whip")
    if config.auth.enabled:
        names.append("jwt")
    return tuple(names)


def _import_all(names: tuple[str, ...]) -> None:
    for name in names:
        importlib.import_module(name)


class ServerState(enum.Enum):
    STARTING = "starting"
    SERVING = "serving"
    DRAINING = "draining"
    STOPPED = "stopped"


@dataclass(frozen=True, slots=True)
class Route:
    """A WebSocket route, parsed from the request path."""

    role: auth.Role
    room: str | None
    format: str
    token: str | None


def parse_route(path: str, authorization: str | None) -> Route | tuple[int, str, str]:
    """Request path → :class:`Route`, or (HTTP status, code, message) when it is wrong."""
    url = urlsplit(path)
    allowed: tuple[str, ...]
    if url.path == PUBLISH_PATH:
        role = auth.Role.PUBLISH
        allowed = ("room", "token")
    elif url.path == SUBSCRIBE_PATH:
        role = auth.Role.SUBSCRIBE
        allowed = ("room", "token", "format")
    else:
        return 404, "not_found", f"no WebSocket endpoint at {url.path[:80]!r}"
    try:
        qs = parse_qs(url.query, keep_blank_values=True, max_num_fields=10)
    except ValueError:
        return 400, "malformed", "too many query parameters"
    unknown = sorted(set(qs) - set(allowed))
    if unknown:
        return 400, "malformed", f"unknown query parameter(s) {unknown!r}; allowed: {list(allowed)}"
    room = qs.get("room", [None])[-1]
    if room is not None and not ROOM_RE.fullmatch(room):
        return 400, "malformed", f"room={room[:80]!r} must match {ROOM_RE.pattern}"
    if role is auth.Role.SUBSCRIBE and room is None:
        return 400, "malformed", "subscribe needs ?room="
    fmt = qs.get("format", ["msgpack"])[-1]
    if fmt not in FORMATS:
        return 400, "bad_settings", f"format={fmt[:40]!r} not in {FORMATS}"
    token = qs.get("token", [None])[-1]
    if token is None and authorization and authorization.lower().startswith("bearer "):
        token = authorization[7:].strip()
    return Route(role, room, fmt, token)


class RealtimeGate:
    """How long to pause reading so that live audio stays near real time.

    A token bucket in audio seconds: by wall time ``t`` since the session started the
    client may have sent ``burst_s + ratio · t`` seconds of audio. Pure: ``now`` is
    passed in.
    """

    def __init__(self, ratio: float, burst_s: float) -> None:
        self.ratio = ratio
        self.burst_s = burst_s
        self._t0: float | None = None

    def delay(self, audio_s: float, now: float) -> float:
        if self._t0 is None:
            self._t0 = now
        ahead = audio_s - (self.burst_s + self.ratio * (now - self._t0))
        return ahead / self.ratio if ahead > 0 else 0.0


class MessageRate:
    """A token bucket of messages: ``rate`` per second on average, ``burst`` at once.

    Audio is policed by :class:`RealtimeGate`; this bounds the messages themselves, since
    a flood of tiny ones costs the server per message, not per sample. Pure: ``now`` is
    passed in.
    """

    def __init__(self, rate: float, burst: float) -> None:
        self.rate = rate
        self.burst = burst
        self._tokens = burst
        self._t: float | None = None

    def take(self, now: float) -> bool:
        """One message at ``now``: True if allowed."""
        if self._t is not None:
            self._tokens = min(self.burst, self._tokens + (now - self._t) * self.rate)
        self._t = now
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True


class App:
    """One server process. Build, ``await start()``, ``await shutdown()``.

    Args:
        config: the whole service configuration.
        registry: where metrics go (a fresh one per App in tests).
        session_factory: builds engine sessions (tests may wrap it).
        worker: this process's index among ``--workers N`` (0 when it runs alone); sent
            as ``worker`` in ``/readyz``, ``started`` and ``subscribed``.
    """

    def __init__(
        self,
        config: Config,
        registry: CollectorRegistry | None = None,
        *,
        session_factory: SessionFactory = default_session_factory,
        worker: int = 0,
    ) -> None:
        self.config = config
        self.worker = worker
        self.registry = registry if registry is not None else CollectorRegistry()
        self.metrics = Metrics.create(self.registry)
        # The per-message metrics: plain numbers, read by the registry when scraped.
        self._audio = self.metrics.audio_seconds.values
        self._frames = self.metrics.frames_sent.values
        self._chunk = self.metrics.chunk_seconds
        self.hub = Hub(config.limits.subscriber_max_lag_s)
        self._trusted_proxies = auth.trusted_networks(config.server.trusted_proxies)
        self.broker: Broker = make_broker(config.broker, self.hub, self.metrics)
        self.session_factory = session_factory
        self.state = ServerState.STARTING
        self._server: Server | None = None
        self._lag_probe: asyncio.Future[None] | None = None
        self._sessions_total = 0
        self._sessions_by_addr: collections.Counter[str] = collections.Counter()
        #: the open connections' handlers, woken by shutdown (lipstream.server.interrupt)
        self._publishers: set[Waker] = set()
        self._subscribers: set[Waker] = set()
        self._analyzer = http.Analyzer(
            config.limits.max_analyze_concurrent,
            config.server.http_timeout_s,
            lambda status: self.metrics.analyze_requests.labels(status=str(status)).inc(),
            self._count_analyzed,
        )
        self._batcher = (
            AnalysisBatcher(self._batch_step, config.server.batch_window_ms / 1000.0)
            if config.server.batch_analysis
            else None
        )
        #: POST /v1/whip and its sessions: made once :func:`later_modules` are imported
        #: (:meth:`loaded`); None until then, and always when webrtc.enabled is false
        self.whip: WhipIngest | None = None
        self._later: asyncio.Future[None] | None = None
        self.port = 0

    # ------------------------------------------------------------------ for server/whip.py

    @property
    def serving(self) -> bool:
        return self.state is ServerState.SERVING

    @property
    def publishers(self) -> set[Waker]:
        """The publisher handlers' wakers (WebSocket and WHIP), interrupted by shutdown."""
        return self._publishers

    def client_address(self, conn: ServerConnection, request: Request) -> str:
        """The address the per-client session limit counts (trusted proxies applied)."""
        return auth.client_address(
            str(conn.remote_address[0]) if conn.remote_address else "?",
            list(request.headers.raw_items()),
            self._trusted_proxies,
        )

    def admit(self, addr: str) -> str | None:
        """Count a new session of ``addr``; or which limit refuses it (``"server"``, ...)."""
        lim = self.config.limits
        if self._sessions_total >= lim.max_sessions:
            return "server"
        if self._sessions_by_addr[addr] >= lim.max_sessions_per_client:
            return "client address"
        self._sessions_total += 1
        self._sessions_by_addr[addr] += 1
        return None

    def release(self, addr: str) -> None:
        """A session admitted by :meth:`admit` is over."""
        self._sessions_total -= 1
        self._sessions_by_addr[addr] -= 1
        if self._sessions_by_addr[addr] <= 0:
            del self._sessions_by_addr[addr]

    def relay(self, room: str | None, out: list[ServerMessage]) -> None:
        self._relay(room, out)

    async def receive(self, proto: PublishProtocol, data: str | bytes) -> list[ServerMessage]:
        return await self._receive(proto, data)

    def _batch_step(self, sessions: int, rows: int) -> None:
        self.metrics.analysis_step_sessions.observe(sessions)

    # ------------------------------------------------------------------ lifecycle

    async def start(self, *, sock: socket.socket | None = None) -> None:
        """Open the broker and start listening (``config.server.host/port`` or ``sock``)."""
        assert self.state is ServerState.STARTING, f"start() in state {self.state}"
        s, lim = self.config.server, self.config.limits
        await self.broker.start()
        # websockets' own hard limit sits above ours so that an oversize message still
        # gets an in-band ``too_big`` error from the protocol (PROTOCOL.md §Limits).
        hard_max = 4 * max(lim.max_audio_bytes, lim.max_control_bytes)
        kwargs: dict[str, Any] = {}
        if sock is not None:
            kwargs["sock"] = sock
        else:
            kwargs.update(host=s.host, port=s.port, reuse_port=s.workers > 1)
        self._server = await serve(
            self._handler,
            process_request=self._process_request,
            create_connection=http.connection_class(hard_max, lim.max_analyze_bytes),
            compression=None,  # PCM barely compresses; mouth states are tiny
            max_size=hard_max,
            max_queue=lim.ws_max_queue,
            write_limit=lim.ws_write_limit,
            open_timeout=s.http_timeout_s,
            ping_interval=20,
            ping_timeout=20,
            close_timeout=5,
            server_header=http.SERVER_HEADER,
            logger=_WebsocketsLog(logging.getLogger("websockets.server")),
            **kwargs,
        )
        self.port = self._server.sockets[0].getsockname()[1]
        self.state = ServerState.SERVING
        self._lag_probe = asyncio.ensure_future(self._watch_loop_lag())
        self._import_later()

    def _import_later(self) -> asyncio.Future[None]:
        """Start importing :func:`later_modules` in a thread (once); its future.

        Listening does not wait for them; a request that needs one waits for the rest of
        the import only (:meth:`loaded`). The thread shares the interpreter, so for that
        half second or so the event loop runs at part speed: sessions are served, a little
        slower, rather than refused."""
        if self._later is None:
            loop = asyncio.get_running_loop()
            self._later = loop.run_in_executor(None, _import_all, later_modules(self.config))
            self._later.add_done_callback(self._imported)
        return self._later

    def _imported(self, fut: asyncio.Future[None]) -> None:
        if fut.cancelled():
            return
        if (exc := fut.exception()) is not None:
            log.error(
                "importing %s failed (%s): the sessions that need it (WHIP, Opus) will fail",
                ", ".join(later_modules(self.config)),
                exc,
                exc_info=exc,
            )
            return
        if self.config.webrtc.enabled and self.whip is None:
            from lipstream.server.whip import WhipIngest  # imported by now: no wait

            self.whip = WhipIngest(self)

    async def loaded(self) -> None:
        """Wait until what :meth:`start` imports after listening is imported (and the WHIP
        ingest made); raises what the import raised (aiortc not installed ...)."""
        fut = self._import_later()
        await asyncio.shield(fut)
        self._imported(fut)  # (its done callback ran before this task resumed: a no-op)

    async def _watch_loop_lag(self, period: float = LOOP_LAG_PERIOD_S) -> None:
        """Observe how late a ``period`` timer fires: the loop's queueing delay, which
        every chunk and frame of every connection waits on top of its own work."""
        loop = asyncio.get_running_loop()
        while True:
            t0 = loop.time()
            await asyncio.sleep(period)
            self.metrics.loop_lag_seconds.observe(max(0.0, loop.time() - t0 - period))

    async def shutdown(self) -> None:
        """Drain and stop (idempotent): see the module docstring."""
        if self.state in (ServerState.DRAINING, ServerState.STOPPED) or self._server is None:
            return
        self.state = ServerState.DRAINING
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.config.server.drain_timeout_s
        log.info("shutting down: draining %d publisher session(s)", len(self._publishers))
        # Still listening while publishers drain: /readyz answers 503 (PROTOCOL.md) and
        # new WebSockets get 503 ``capacity``, rather than a refused connection.
        for w in list(self._publishers):
            w.interrupt(Reason.SHUTDOWN)
        if self._publishers:
            await asyncio.wait(
                {w.task for w in self._publishers}, timeout=max(0.0, deadline - loop.time())
            )
        for w in list(self._subscribers):
            w.interrupt(Reason.SHUTDOWN)
        self._server.close(close_connections=False)  # stop accepting
        try:
            await asyncio.wait_for(self._server.wait_closed(), max(0.01, deadline - loop.time()))
        except TimeoutError:
            log.warning(
                "drain timeout: aborting %d connection(s)", len(self._server.all_connections)
            )
            for conn in list(self._server.all_connections):
                conn.transport.abort()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
        await self.broker.close()
        if self._lag_probe is not None:
            self._lag_probe.cancel()
        self.state = ServerState.STOPPED
        log.info("stopped")

    # ------------------------------------------------------------------ HTTP

    async def _process_request(self, conn: ServerConnection, request: Request) -> Response | None:
        try:
            resp = await self._route_http(conn, request)
            if resp is not None and request.method == "HEAD":
                # HEAD: the headers GET would send (Content-Length included), no body.
                resp = dataclasses.replace(resp, body=b"")
            return resp
        except Exception:
            log.error("HTTP handler failed", exc_info=True)
            self.metrics.protocol_errors.labels(reason=ErrorCode.INTERNAL.value).inc()
            return http.error_response(conn, 500, "internal", "internal error")

    async def _route_http(self, conn: ServerConnection, request: Request) -> Response | None:
        url = urlsplit(request.path)
        method = request.method
        if url.path in (PUBLISH_PATH, SUBSCRIBE_PATH):
            if method != "GET":
                return http.error_response(
                    conn, 405, "malformed", f"use GET (a WebSocket upgrade), not {method}"
                )
            return self._check_ws(conn, request)
        if url.path == WHIP_PATH or url.path.startswith(WHIP_PATH + "/"):
            if not self.config.webrtc.enabled:
                return http.error_response(
                    conn, 404, "not_found", "WHIP ingest is off here (webrtc.enabled = false)"
                )
            if self.whip is None:
                await self.loaded()  # the first offers after the start wait for aiortc
            assert self.whip is not None
            return await self.whip.route(conn, request, url.path, url.query)
        if url.path == "/v1/analyze":
            if method != "POST":
                return http.error_response(
                    conn, 405, "malformed", f"use POST with a WAV body, not {method}"
                )
            return await self._analyze(conn, request, url.query)
        if method not in ("GET", "HEAD"):
            return http.error_response(conn, 405, "malformed", f"method {method[:20]} not allowed")
        if url.path == "/healthz":
            return http.response(conn, 200, "ok\n")
        if url.path == "/readyz":
            ready = self.state is ServerState.SERVING
            body = {
                "ready": ready,
                "state": self.state.value,
                "broker": self.broker.status(),
                "worker": self.worker,
                "pid": os.getpid(),
            }
            # A broker outage does not fail readiness: local sessions still work, and
            # failing every replica at once on a Redis blip would take the service down.
            return http.json_response(conn, 200 if ready else 503, body)
        if url.path == "/metrics":
            refusal = auth.check_metrics(self.config.auth, request.headers.get("Authorization"))
            if refusal is not None:
                return http.error_response(conn, refusal.status, refusal.code, refusal.message)
            return http.response(
                conn, 200, generate_latest(self.registry), CONTENT_TYPE_LATEST.split(";")[0]
            )
        root = self.config.static_path()
        if root is not None:
            found = await http.read_static(root, url.path)
            if found is not None:
                return http.response(conn, 200, found[0], found[1])
        return http.error_response(conn, 404, "not_found", f"nothing at {url.path[:80]!r}")

    def _check_ws(self, conn: ServerConnection, request: Request) -> Response | None:
        """Auth and route checks before the WebSocket handshake; None lets it proceed."""
        if self.state is not ServerState.SERVING:
            return http.error_response(conn, 503, "capacity", "server is shutting down")
        route = parse_route(request.path, request.headers.get("Authorization"))
        if not isinstance(route, Route):
            status, code, message = route
            self.metrics.protocol_errors.labels(reason=code).inc()
            log.info("handshake refused: HTTP %d %s: %s", status, code, message)
            return http.error_response(conn, status, code, message)
        refusal = auth.check(
            self.config.auth,
            origin=request.headers.get("Origin"),
            token=route.token,
            room=route.room,
            role=route.role,
        )
        if refusal is not None:
            self.metrics.protocol_errors.labels(reason=refusal.code).inc()
            log.info(
                "handshake refused: HTTP %d %s: %s", refusal.status, refusal.code, refusal.message
            )
            return http.error_response(conn, refusal.status, refusal.code, refusal.message)
        return None

    def _count_analyzed(self, seconds: float) -> None:
        self._audio["analyze"] += seconds

    async def _analyze(self, conn: ServerConnection, request: Request, query: str) -> Response:
        def refuse(status: int, code: str, message: str) -> Awaitable[Response]:
            log.info("analyze refused: HTTP %d %s: %s", status, code, message)
            return self._analyzer.refuse(conn, request, status, code, message)

        if self.state is not ServerState.SERVING:
            return await refuse(503, "capacity", "server is shutting down")
        if getattr(request, "body_too_large", False):
            return await refuse(
                413,
                "too_big",
                f"body over max_analyze_bytes={self.config.limits.max_analyze_bytes}",
            )
        try:
            q = http.parse_analyze_query(query)
        except InvalidInput as exc:
            return await refuse(400, "bad_settings", str(exc))
        refusal = auth.check_analyze(
            self.config.auth,
            origin=request.headers.get("Origin"),
            token=q.token or auth.bearer(request.headers.get("Authorization")),
        )
        if refusal is not None:
            self.metrics.protocol_errors.labels(reason=refusal.code).inc()
            return await refuse(refusal.status, refusal.code, refusal.message)
        resp = await self._analyzer.handle(conn, request, q)
        # One line per analysis, as per session (websockets' own line is at debug).
        log.info("analyze: HTTP %d, format=%s", resp.status_code, q.format)
        return resp

    # ------------------------------------------------------------------ WebSockets

    async def _handler(self, ws: ServerConnection) -> None:
        assert ws.request is not None
        route = parse_route(ws.request.path, ws.request.headers.get("Authorization"))
        assert isinstance(route, Route), "checked in process_request"
        addr = self.client_address(ws, ws.request)
        which = self.admit(addr)
        if which is not None:
            await self._send_error(
                ws, Error(ErrorCode.CAPACITY, f"session limit of this {which} reached")
            )
            return
        try:
            if route.role is auth.Role.PUBLISH:
                await self._publish(ws, route)
            else:
                await self._subscribe(ws, route)
        except ConnectionClosed:
            pass
        except Exception:
            log.error("connection handler failed", exc_info=True)
            # Don't include exception details, which may be security-sensitive.
            await self._send_error(ws, Error(ErrorCode.INTERNAL, "internal error"))
        finally:
            self.release(addr)

    async def _send_error(self, ws: ServerConnection, err: Error) -> None:
        self.metrics.protocol_errors.labels(reason=err.code.value).inc()
        with contextlib.suppress(ConnectionClosed):
            await ws.send(encode_json(err))
            await ws.close(close_code(err), err.code.value)

    async def _next(self, ws: ServerConnection, waker: Waker) -> str | bytes | Reason:
        """The next message, or why there is none (IDLE, SHUTDOWN).

        One ``ws.recv()`` per message, awaited directly (:class:`Waker`). Once shutdown
        has begun, messages already received are still returned (their frames are
        flushed with the rest), then SHUTDOWN.
        """
        while True:
            reason = waker.reason
            if reason is None:
                data = await waker.wait(ws.recv(), idle=True)
                if data is not None:
                    return data
                continue
            if reason is not Reason.SHUTDOWN:
                return reason
            try:
                # A message already queued completes recv() without suspending; an
                # empty queue hits the zero timeout at the next loop iteration.
                async with asyncio.timeout(0):
                    return await ws.recv()
            except TimeoutError:
                return Reason.SHUTDOWN

    async def _publish(self, ws: ServerConnection, route: Route) -> None:
        lim = self.config.limits
        sid = secrets.token_hex(8)
        proto = PublishProtocol(
            sid,
            lim.protocol_limits(),
            room=route.room,
            worker=self.worker,
            session_factory=self.session_factory,
            decoders=DECODERS,
        )
        gate = RealtimeGate(lim.realtime_ratio, lim.realtime_burst_s)
        audio, chunk = self._audio, self._chunk
        rate = MessageRate(lim.max_messages_per_s, lim.message_burst)
        waker = Waker(lim.idle_timeout_s)
        self._publishers.add(waker)
        client_open = True
        #: why the session ended, for its last log line
        outcome = "closed"
        self.metrics.sessions_active.inc()
        log.debug("session %s open (room=%s)", sid, route.room)
        try:
            while True:
                got = await self._next(ws, waker)
                if got is Reason.IDLE:
                    out: list[ServerMessage] = [
                        proto.fail(
                            ErrorCode.IDLE_TIMEOUT,
                            f"nothing received for idle_timeout_s={lim.idle_timeout_s}",
                        )
                    ]
                elif got is Reason.SHUTDOWN:
                    out = proto.finish(EndReason.SHUTDOWN)
                elif not rate.take(time.monotonic()):
                    out = [
                        proto.fail(
                            ErrorCode.RATE_LIMITED,
                            f"more than max_messages_per_s={lim.max_messages_per_s:g} messages "
                            f"a second (bursts of message_burst={lim.message_burst:g})",
                        )
                    ]
                else:
                    assert isinstance(got, (str, bytes))
                    t0 = time.perf_counter()
                    before = proto.samples
                    out = await self._receive(proto, got)
                    if isinstance(got, bytes) and proto.start is not None:
                        chunk.observe(time.perf_counter() - t0)
                        audio["live"] += (proto.samples - before) / proto.start.sample_rate
                await self._emit(ws, proto, route.room, out)
                for m in out:
                    if isinstance(m, Started):
                        log.info(
                            "session %s started: room=%s sample_rate=%d fps=%d filter=%s",
                            sid,
                            route.room,
                            m.sample_rate,
                            m.fps,
                            m.filter,
                        )
                    elif isinstance(m, Ended):
                        outcome = m.reason
                    elif isinstance(m, Error):
                        outcome = m.code.value
                if proto.state in (State.ENDED, State.FAILED):
                    last = out[-1] if out else None
                    code = 1001 if last is None or got is Reason.SHUTDOWN else close_code(last)
                    await ws.close(code)
                    return
                if proto.start is not None:
                    wait = gate.delay(proto.samples / proto.start.sample_rate, time.monotonic())
                    if wait > 0:
                        self.metrics.throttled_seconds.inc(wait)
                        # Ended early by shutdown, which then flushes.
                        await waker.wait(asyncio.sleep(wait))
        except ConnectionClosed:
            client_open = False
            outcome = "disconnect"
            if proto.state is State.STREAMING:
                # Subscribers still get the flushed tail and an ``ended``.
                self._relay(route.room, proto.finish(EndReason.DISCONNECT))
        finally:
            if proto.start is not None and proto.state is not State.ENDED:
                # Failed (an error, the idle timeout, our bug): the room is told it ended.
                end = Ended(sid, proto.frames, proto.samples, EndReason.ERROR.value)
                self._relay(route.room, [end])
            waker.close()
            self._publishers.discard(waker)
            self.metrics.sessions_active.dec()
            if proto.start is not None:
                log.info(
                    "session %s ended: %s, %d frames, %.2f s of audio",
                    sid,
                    outcome,
                    proto.frames,
                    proto.samples / proto.start.sample_rate,
                )
            log.debug("session %s closed (%s, open=%s)", sid, proto.state.value, client_open)

    async def _receive(self, proto: PublishProtocol, data: str | bytes) -> list[ServerMessage]:
        """``proto.receive(data)``, with the analysis and the tracker in the shared
        per-iteration step."""
        if self._batcher is None:
            return proto.receive(data)
        staged = proto.stage(data)
        if not isinstance(staged, Staged):
            return staged
        return proto.complete(staged, *await self._batcher.analyse(staged))

    def _relay(self, room: str | None, out: list[ServerMessage]) -> None:
        """Room messages of a publisher: everything but errors; a ``mouths`` as its frames."""
        if room is None:
            return
        for m in out:
            if isinstance(m, Mouths):
                for f in m.frames:
                    self.broker.publish(room, f)
            elif isinstance(m, Started | Mouth | Ended):
                self.broker.publish(room, m)

    async def _emit(
        self,
        ws: ServerConnection,
        proto: PublishProtocol,
        room: str | None,
        out: list[ServerMessage],
    ) -> None:
        if not out:
            return
        fmt = proto.start.format if proto.start is not None else "json"
        self._relay(room, out)
        frames = self._frames
        for m in out:
            if isinstance(m, Mouth):
                frames["publish"] += 1
            elif isinstance(m, Mouths):
                frames["publish"] += len(m.frames)
            elif isinstance(m, Error):
                self.metrics.protocol_errors.labels(reason=m.code.value).inc()
                log.info("session %s: %s: %s", proto.session_id, m.code.value, m.message)
            await ws.send(encode(m, fmt))

    async def _subscribe(self, ws: ServerConnection, route: Route) -> None:
        assert route.room is not None
        sub = self.hub.subscribe(
            route.room, self.config.limits.subscriber_queue, self.metrics.dropped_frames.inc
        )
        self.metrics.subscribers_active.inc()
        sock = ws.transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SUBSCRIBER_SNDBUF)
        waker = Waker()
        self._subscribers.add(waker)
        # One task for the connection's life: a subscriber sends nothing, so whatever
        # it sends, or its going away, ends the subscription.
        reader = asyncio.ensure_future(self._watch_subscriber(ws, waker))
        fmt = route.format
        log.info("subscriber joined room %s (format=%s)", route.room, fmt)
        try:
            await ws.send(encode_json(Subscribed(route.room, fmt, worker=self.worker)))
            while (m := await waker.wait(sub.get())) is not None:
                await self._send_sub(ws, m, fmt)
                # Whatever else is queued goes out without a wait per message.
                await self._send_queued(ws, sub, fmt)
            if waker.reason is Reason.INPUT:
                await self._send_error(ws, Error(ErrorCode.BAD_STATE, "subscribers send nothing"))
            elif waker.reason is Reason.SHUTDOWN:
                # Send what is queued (publishers have flushed), then go.
                await self._send_queued(ws, sub, fmt)
                await ws.close(1001)
        finally:
            reader.cancel()
            self._subscribers.discard(waker)
            self.hub.unsubscribe(sub)
            self.metrics.subscribers_active.dec()
            log.info("subscriber left room %s", route.room)

    async def _send_sub(self, ws: ServerConnection, m: ServerMessage, fmt: str) -> None:
        if isinstance(m, Mouth):
            self._frames["subscribe"] += 1
        await ws.send(encode(m, fmt))

    async def _send_queued(self, ws: ServerConnection, sub: Subscription, fmt: str) -> None:
        while (m := sub.get_nowait()) is not None:
            await self._send_sub(ws, m, fmt)

    @staticmethod
    async def _watch_subscriber(ws: ServerConnection, waker: Waker) -> None:
        try:
            await ws.recv()
        except ConnectionClosed:
            waker.interrupt(Reason.DISCONNECT)
        else:
            waker.interrupt(Reason.INPUT)


@contextlib.asynccontextmanager
async def running(
    config: Config, registry: CollectorRegistry | None = None, **kw: Any
) -> AsyncIterator[App]:
    """An :class:`App` serving for the ``async with`` block, shut down after (tests,
    embedding); what it imports after listening is imported before the block runs."""
    app = App(config, registry, **kw)
    await app.start()
    try:
        await app.loaded()
        yield app
    finally:
        await app.shutdown()
