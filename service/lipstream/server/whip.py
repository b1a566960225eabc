"""WHIP ingest (RFC 9725): a WebRTC peer's Opus audio in, mouth states out.

Theory of operation
-------------------
``POST /v1/whip?room=R&outputs=key,viseme&...`` carries an SDP offer. Before anything
is allocated the request is checked, in this order: the service is serving; the body is
``application/sdp`` and at most ``webrtc.max_sdp_bytes``; the query parameters are known
(:func:`parse_query`) and the room name is valid; the token (``Authorization: Bearer``,
or ``?token=``) allows publishing into the room; the offer has one audio track with Opus
(:func:`check_offer`); the query makes a valid ``start`` for the same
:class:`~lipstream.core.protocol.PublishProtocol` a WebSocket publisher gets (so the
settings are parsed and checked by the protocol's own code: one settings type); and the
session limits have room. Any refusal is a 4xx/503 JSON error naming the bad value;
only then is an aiortc ``RTCPeerConnection`` made, which gathers host candidates on
the configured addresses only (:mod:`lipstream.rtc`). The answer is ``201 Created``
with the SDP answer and a ``Location`` (``/v1/whip/<id>``, unguessable).

One task per session (:meth:`WhipIngest._run`) then receives the decoded audio frames
from aiortc (Opus decoded by aiortc, with PyAV's libopus), mixes them to mono ``s16le``
at the session's rate and feeds them to the protocol as audio messages (one frame, or
every frame that queued up while the previous push ran: :func:`drain`); the messages
that come back go to the room (exactly as a WebSocket publisher's) and, when the offer
opened a data channel, to the publisher on it (the same bytes as on a WebSocket: JSON
text for control messages, ``mouth`` in the session's format). The session ends with
``DELETE`` on its resource (``ended``, reason ``end``), when no audio frame arrives for
``limits.idle_timeout_s`` (``idle_timeout``), when the peer connection fails or closes
(the peer vanished: ICE consent lost; reason ``disconnect``), on shutdown, or on an error;
then the peer connection is closed, which closes its UDP ports.

The sample clock follows RTP timestamps: a gap (packets lost, or never sent while the
sender was muted) up to :data:`MAX_GAP_S` is filled with silence, so later frames keep
their place on the sender's timeline; a longer jump is taken as a new start and not filled.
A session that falls more than :data:`MAX_BEHIND_S` behind its audio (the server
overloaded) drops the oldest decoded audio (``lipstream_webrtc_dropped_seconds``); its
clock then skips what was dropped.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import re
import secrets
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final, Protocol

import av
from aiortc import MediaStreamTrack, RTCDataChannel, RTCPeerConnection, RTCSessionDescription
from aiortc.jitterbuffer import JitterBuffer
from aiortc.mediastreams import MediaStreamError
from aiortc.sdp import SessionDescription
from websockets.asyncio.server import ServerConnection
from websockets.http11 import Request, Response

from lipstream import rtc
from lipstream.core.errors import InvalidInput
from lipstream.core.protocol import (
    OPUS_RATES,
    START_FIELDS,
    TUNING_FIELDS,
    Ended,
    EndReason,
    Error,
    ErrorCode,
    Mouth,
    Mouths,
    PublishProtocol,
    ServerMessage,
    State,
    encode,
    encode_json,
    parse_tuning_value,
    settings_fields,
)
from lipstream.core.settings import SETTINGS_FIELDS, StreamSettings, query_values
from lipstream.server import auth, http
from lipstream.server.interrupt import Reason, Waker

if TYPE_CHECKING:
    from lipstream.config import Config
    from lipstream.core.protocol import SessionFactory
    from lipstream.server.metrics import Metrics

log = logging.getLogger("lipstream.server.whip")

WHIP_PATH: Final = "/v1/whip"
#: A session's resource (the ``Location`` of the answer).
RESOURCE_RE: Final = re.compile(r"/v1/whip/([0-9a-f]{32})")
#: m= sections an offer may have: one audio, one data channel, and one video track, which
#: is answered ``inactive`` (OBS Studio's WHIP output always offers video).
MAX_M_SECTIONS: Final = 3
#: ``start`` fields a query parameter may set (besides the tuning names, as ``?tau1=``):
#: all but the message's own, the encoding (Opus, by the offer) and the tuning object.
START_PARAMS: Final = tuple(f for f in START_FIELDS if f not in ("type", "v", "encoding", "tuning"))
#: Those of :data:`START_PARAMS` that are not the stream's settings
#: (:class:`~lipstream.core.settings.StreamSettings`, read by its ``from_query``).
TRANSPORT_PARAMS: Final = tuple(f for f in START_PARAMS if f not in SETTINGS_FIELDS)
#: Every query parameter ``POST /v1/whip`` knows.
QUERY_PARAMS: Final = (*START_PARAMS, "room", "token", *TUNING_FIELDS)
#: The sample rate of a WHIP session when the query names none: Opus's own.
DEFAULT_RATE: Final = 48000
#: RTP clock of Opus (RFC 7587): the time base of aiortc's decoded frames.
OPUS_CLOCK: Final = 48000
#: Longest gap in the RTP timestamps filled with silence (a longer one is a new start).
MAX_GAP_S: Final = 2.0
#: Decoded audio a session may have waiting in aiortc's track queue; beyond it the oldest
#: is dropped: UDP has no back-pressure, so a server that falls behind sheds load rather
#: than holding ever more audio (aiortc's queue is unbounded).
MAX_BEHIND_S: Final = 2.0
#: Opus packet duration aiortc's decoder hands out per frame (20 ms: what clients send).
FRAME_S: Final = 0.02
#: Most decoded audio one engine push takes (in 20 ms frames): what has queued up in
#: aiortc's track while the previous push ran goes in one push (see :func:`drain`).
MAX_PUSH_FRAMES: Final = 25
#: Messages held for a data channel that is not open yet (the oldest are dropped).
MAX_PENDING: Final = 256
#: How long DELETE waits for the session's last frames and ``ended`` to go out.
DELETE_WAIT_S: Final = 5.0


class Refusal(Exception):
    """An offer refused before anything is allocated: (status, code, message)."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(message)
        self.status, self.code, self.message = status, code, message


@dataclass(frozen=True, slots=True)
class WhipQuery:
    start: str  #: the ``start`` message the query makes (JSON text)
    room: str | None
    token: str | None


def parse_query(query: str) -> WhipQuery:
    """``POST /v1/whip``'s query → the ``start`` it stands for; :class:`Refusal` if it is
    not one. Values are read as ``--set`` values are (numbers, ``true``/``false``, else
    strings); ``outputs`` is comma-separated. Whether the values are right is for
    :class:`PublishProtocol` to say, as for a WebSocket ``start``."""
    try:
        one = query_values(query, QUERY_PARAMS)
    except InvalidInput as exc:
        raise Refusal(400, "malformed", str(exc)) from None
    try:
        settings = StreamSettings.from_query(one)  # as /v1/analyze reads its query
    except InvalidInput as exc:
        raise Refusal(400, "bad_settings", str(exc)) from None
    start: dict[str, Any] = {
        "type": "start",
        "v": 1,
        "sample_rate": DEFAULT_RATE,
        **settings_fields(settings),
    }
    if settings.tuning:
        start["tuning"] = dict(settings.tuning)
    for k in TRANSPORT_PARAMS:
        if k in one:
            start[k] = parse_tuning_value(one[k])
    if start["sample_rate"] not in OPUS_RATES:
        raise Refusal(
            400,
            "bad_settings",
            f"sample_rate={one.get('sample_rate', '')[:20]!r} not in {OPUS_RATES} for WHIP",
        )
    return WhipQuery(json.dumps(start), one.get("room"), one.get("token"))


def check_offer(sdp: str) -> None:
    """:class:`Refusal` (400) unless ``sdp`` is an offer of one Opus audio track, sent
    by the client, and at most a data channel and one video track (declined) besides."""
    try:
        desc = SessionDescription.parse(sdp)
    except Exception:  # aiortc's parser raises whatever the text trips it on
        raise Refusal(400, "bad_offer", "the body is not an SDP offer") from None
    media = desc.media
    if not media:
        raise Refusal(400, "bad_offer", "the offer has no m= section (is the body SDP?)")
    kinds = [m.kind for m in media]
    audio = [m for m in media if m.kind == "audio"]
    if not audio:
        raise Refusal(
            400, "bad_offer", f"the offer has no audio track (its m= sections: {kinds}); send one"
        )
    for m in media:
        if m.kind not in ("audio", "video", "application"):
            raise Refusal(
                400, "bad_offer", f"a {m.kind} m= section is not accepted; offer one audio track"
            )
    n_video = kinds.count("video")
    if n_video > 1:
        raise Refusal(
            400, "bad_offer", f"the offer has {n_video} video tracks; at most one (it is declined)"
        )
    if len(media) > MAX_M_SECTIONS:
        raise Refusal(
            400,
            "bad_offer",
            f"the offer has {len(media)} m= sections {kinds[:12]}; at most "
            f"{MAX_M_SECTIONS}: one audio track, one data channel, one video track",
        )
    if len(audio) > 1:
        raise Refusal(400, "bad_offer", f"the offer has {len(audio)} audio tracks; send one")
    a = audio[0]
    names = [c.mimeType.split("/", 1)[-1] for c in a.rtp.codecs]
    if not any(n.lower() == "opus" for n in names):
        raise Refusal(
            400, "bad_offer", f"the audio track offers no Opus (it offers {names[:10]}); send Opus"
        )
    if a.direction not in (None, "sendonly", "sendrecv"):
        raise Refusal(
            400,
            "bad_offer",
            f"the audio track is {a.direction!r}; a WHIP client sends it (sendonly)",
        )


class MonoPcm:
    """aiortc's decoded frames (s16, stereo, 48 kHz, ``pts`` in RTP ticks) → mono
    ``s16le`` bytes at ``rate``, gaps in the timestamps filled with silence."""

    def __init__(self, rate: int) -> None:
        self.rate = rate
        self._resampler = av.AudioResampler(format="s16", layout="mono", rate=rate)
        self._next_pts: int | None = None

    def push(self, frame: av.AudioFrame) -> bytes:
        out = b""
        pts = frame.pts
        if pts is not None and frame.time_base is not None:
            ticks = int(pts * frame.time_base * OPUS_CLOCK)
            if self._next_pts is not None:
                gap = ticks - self._next_pts
                if 0 < gap <= MAX_GAP_S * OPUS_CLOCK:
                    out = bytes(2 * (gap * self.rate // OPUS_CLOCK))
            self._next_pts = ticks + int(frame.samples * OPUS_CLOCK / frame.sample_rate)
        frame.pts = None  # the resampler keeps its own clock: samples in, samples out
        for f in self._resampler.resample(frame):
            out += f.to_ndarray().astype("<i2").tobytes()
        return out

    def resync(self) -> None:
        """Take the next frame's timestamp as is: audio dropped on purpose is not filled."""
        self._next_pts = None


def shed(track: Any, keep: int) -> int:
    """Drop the oldest decoded frames from aiortc's track queue beyond ``keep``; how many.

    The queue's end-of-track marker (``None``) is kept."""
    q = getattr(track, "_queue", None)
    if not isinstance(q, asyncio.Queue):
        return 0
    n = 0
    while q.qsize() > keep:
        item = q.get_nowait()
        if item is None:
            q.put_nowait(None)
            break
        n += 1
    return n


def drain(track: Any, most: int) -> list[Any]:
    """Up to ``most`` decoded frames already waiting in aiortc's track queue, taken
    without waiting (the end-of-track marker, ``None``, stays for ``recv``).

    One push per received frame holds a session to one 20 ms frame per event-loop
    iteration (each push awaits the shared analysis step): once an iteration takes
    longer than 20 ms (many sessions, a contended CPU) every session falls behind for
    good. Pushing what has queued up instead adds no latency when the server keeps up
    (the queue holds one frame) and catches up in one push when it does not; the
    engine is chunk-invariant, so no frame changes."""
    q = getattr(track, "_queue", None)
    out: list[Any] = []
    if not isinstance(q, asyncio.Queue):
        return out
    while len(out) < most and not q.empty():
        item = q.get_nowait()
        if item is None:
            q.put_nowait(None)
            break
        out.append(item)
    return out


@dataclass(eq=False)
class WhipSession:
    """One WHIP publisher: its peer connection, protocol and task."""

    sid: str
    resource: str
    proto: PublishProtocol
    pc: RTCPeerConnection
    room: str | None
    token: str | None
    addr: str
    fmt: str
    track: asyncio.Future[MediaStreamTrack]
    channel: RTCDataChannel | None = None
    pending: list[ServerMessage] = field(default_factory=list)
    waker: Waker | None = None
    task: asyncio.Task[None] | None = None
    ended: asyncio.Event = field(default_factory=asyncio.Event)


def wire(m: ServerMessage, fmt: str) -> str | bytes:
    """A message as a WebSocket carries it: control as JSON text, mouths in ``fmt``."""
    return encode(m, fmt) if isinstance(m, Mouth | Mouths) else encode_json(m)


class Host(Protocol):
    """What :class:`WhipIngest` needs of the server it is part of (the
    :class:`~lipstream.server.app.App`, which builds it): the settings, the metrics and
    the engine of the server's sessions, the admission of a session, and the relay of its
    messages to its room, as for a WebSocket publisher."""

    config: Config
    metrics: Metrics
    worker: int
    session_factory: SessionFactory

    @property
    def serving(self) -> bool: ...

    @property
    def publishers(self) -> set[Waker]: ...

    def client_address(self, conn: ServerConnection, request: Request) -> str: ...

    def admit(self, addr: str) -> str | None: ...

    def release(self, addr: str) -> None: ...

    def relay(self, room: str | None, out: list[ServerMessage]) -> None: ...

    async def receive(self, proto: PublishProtocol, data: str | bytes) -> list[ServerMessage]: ...


class WhipIngest:
    """``/v1/whip`` and its sessions, for one :class:`Host` (the server's App)."""

    def __init__(self, app: Host) -> None:
        self.app = app
        self.sessions: dict[str, WhipSession] = {}
        w = app.config.webrtc
        self._rtc_config = rtc.ice_servers(w.ice_servers, w.turn_username, w.turn_password)
        self._addresses = host_addresses(app.config.server.host, w.host_addresses)

    # ---------------------------------------------------------------- HTTP

    async def route(
        self, conn: ServerConnection, request: Request, path: str, query: str
    ) -> Response:
        method = request.method
        if path == WHIP_PATH:
            if method != "POST":
                return http.error_response(
                    conn, 405, "malformed", f"use POST with an SDP offer, not {method[:20]}"
                )
            status, resp = await self._offer(conn, request, query)
            self.app.metrics.whip_requests.labels(status=str(status)).inc()
            return resp
        m = RESOURCE_RE.fullmatch(path)
        s = self.sessions.get(m.group(1)) if m else None
        if s is None:
            return http.error_response(conn, 404, "not_found", f"no WHIP session at {path[:80]!r}")
        if method == "DELETE":
            return await self._delete(conn, request, s)
        if method == "PATCH":
            await _discard(request)
            resp = http.error_response(
                conn,
                405,
                "not_supported",
                "trickle ICE and ICE restarts are not supported: the answer has every "
                "candidate; send yours in the offer",
            )
            resp.headers["Allow"] = "DELETE"
            return resp
        resp = http.error_response(conn, 405, "malformed", f"use DELETE, not {method[:20]}")
        resp.headers["Allow"] = "DELETE"
        return resp

    def _token(self, request: Request, query_token: str | None) -> str | None:
        return query_token or auth.bearer(request.headers.get("Authorization"))

    async def _offer(
        self, conn: ServerConnection, request: Request, query: str
    ) -> tuple[int, Response]:
        app = self.app
        try:
            sdp = await self._read_offer(request)
            q = parse_query(query)
            if q.room is not None and not auth.ROOM_RE.fullmatch(q.room):
                raise Refusal(
                    400, "malformed", f"room={q.room[:80]!r} must match {auth.ROOM_RE.pattern}"
                )
            refusal = auth.check(
                app.config.auth,
                origin=request.headers.get("Origin"),
                token=self._token(request, q.token),
                room=q.room,
                role=auth.Role.PUBLISH,
            )
            if refusal is not None:
                raise Refusal(refusal.status, refusal.code, refusal.message)
            check_offer(sdp)  # before the engine session is built: it is cheaper
            sid = secrets.token_hex(8)
            proto = PublishProtocol(
                sid,
                app.config.limits.protocol_limits(),
                room=q.room,
                worker=app.worker,
                session_factory=app.session_factory,
            )
            started = proto.receive(q.start)
            if proto.state is State.FAILED:
                err = started[-1]
                assert isinstance(err, Error)
                raise Refusal(400, err.code.value, err.message)
            addr = app.client_address(conn, request)
            which = app.admit(addr)
            if which is not None:
                raise Refusal(503, "capacity", f"session limit of this {which} reached")
        except Refusal as r:
            await _discard(request)
            app.metrics.protocol_errors.labels(reason=r.code).inc()
            return r.status, http.error_response(conn, r.status, r.code, r.message)
        try:
            s, answer = await self._negotiate(sid, proto, q, addr, sdp, started)
        except Refusal as r:
            app.release(addr)
            app.metrics.protocol_errors.labels(reason=r.code).inc()
            return r.status, http.error_response(conn, r.status, r.code, r.message)
        except BaseException:
            app.release(addr)
            raise
        resp = http.response(conn, 201, answer, "application/sdp")
        resp.headers["Location"] = s.resource
        resp.headers["ETag"] = f'"{s.sid}"'
        return 201, resp

    async def _read_offer(self, request: Request) -> str:
        if not self.app.serving:
            raise Refusal(503, "capacity", "server is shutting down")
        ctype = request.headers.get("Content-Type", "").split(";")[0].strip().lower()
        if ctype != "application/sdp":
            raise Refusal(
                415, "bad_offer", f"Content-Type {ctype[:60]!r}; send the offer as application/sdp"
            )
        limit = self.app.config.webrtc.max_sdp_bytes
        stream = getattr(request, "stream", None)
        if getattr(request, "body_too_large", False) or (
            isinstance(stream, http.BodyStream) and stream.length > limit
        ):
            length = request.headers.get("Content-Length", "?")
            raise Refusal(413, "too_big", f"offer of {length} bytes; at most max_sdp_bytes={limit}")
        if not isinstance(stream, http.BodyStream):
            raise Refusal(400, "bad_offer", "empty body; POST an SDP offer")
        body = b""
        try:
            async with asyncio.timeout(self.app.config.server.http_timeout_s):
                while block := await stream.read():
                    body += block
        except (TimeoutError, http.BodyIncomplete):
            raise Refusal(400, "bad_offer", "the offer did not arrive whole") from None
        try:
            return body.decode("utf-8")
        except UnicodeDecodeError:
            raise Refusal(400, "bad_offer", "the offer is not UTF-8 text") from None

    async def _negotiate(
        self,
        sid: str,
        proto: PublishProtocol,
        q: WhipQuery,
        addr: str,
        sdp: str,
        started: list[ServerMessage],
    ) -> tuple[WhipSession, str]:
        loop = asyncio.get_running_loop()
        pc = RTCPeerConnection(self._rtc_config)
        assert proto.start is not None
        s = WhipSession(
            sid=sid,
            resource=f"{WHIP_PATH}/{secrets.token_hex(16)}",
            proto=proto,
            pc=pc,
            room=q.room,
            token=q.token,
            addr=addr,
            fmt=proto.start.format,
            track=loop.create_future(),
        )

        @pc.on("track")
        def on_track(track: MediaStreamTrack) -> None:
            if track.kind == "audio" and not s.track.done():
                for t in pc.getTransceivers():
                    if t.receiver.track is track:
                        low_latency(t.receiver)
                s.track.set_result(track)

        @pc.on("datachannel")
        def on_channel(channel: RTCDataChannel) -> None:
            if s.channel is not None:
                return  # one channel carries the frames; others stay unused
            s.channel = channel
            if channel.readyState == "open":
                self._flush_pending(s)
            else:
                channel.on("open", lambda: self._flush_pending(s))

        @pc.on("connectionstatechange")
        def on_state() -> None:
            if pc.connectionState in ("failed", "closed") and s.waker is not None:
                s.waker.interrupt(Reason.DISCONNECT)

        try:
            with rtc.host_addresses(self._addresses):
                await pc.setRemoteDescription(RTCSessionDescription(sdp, "offer"))
                for t in pc.getTransceivers():
                    if t.kind == "video":
                        t.direction = "inactive"  # declined: nothing is sent or received
                await pc.setLocalDescription(await pc.createAnswer())
        except ValueError as exc:
            await pc.close()
            # aiortc's ValueErrors are about the offer (no common codec, bad fingerprint…)
            raise Refusal(
                400, "bad_offer", f"the offer cannot be answered: {str(exc)[:200]}"
            ) from None
        except BaseException:
            await pc.close()
            raise
        if not s.track.done():
            await pc.close()
            raise Refusal(400, "bad_offer", "the offer's audio track is not sent to the server")
        answer = pc.localDescription.sdp
        public = self.app.config.webrtc.public_address
        if public is not None:
            answer = rtc.rewrite_candidates(answer, public)
        self.sessions[s.resource.rsplit("/", 1)[1]] = s
        self.app.metrics.sessions_active.inc()
        self.app.metrics.webrtc_sessions_active.inc()
        self._emit(s, started)
        s.task = asyncio.ensure_future(self._run(s))
        log.debug("WHIP session %s open (room=%s)", sid, q.room)
        return s, answer

    async def _delete(self, conn: ServerConnection, request: Request, s: WhipSession) -> Response:
        if self.app.config.auth.enabled:
            token = auth.bearer(request.headers.get("Authorization"))
            refusal = auth.check(
                self.app.config.auth,
                origin=request.headers.get("Origin"),
                token=token,
                room=s.room,
                role=auth.Role.PUBLISH,
            )
            if refusal is not None:
                return http.error_response(conn, refusal.status, refusal.code, refusal.message)
        if s.waker is not None:
            s.waker.interrupt(Reason.END)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(DELETE_WAIT_S):
                await s.ended.wait()
        return http.response(conn, 200, "")

    # ---------------------------------------------------------------- the session

    def _flush_pending(self, s: WhipSession) -> None:
        pending, s.pending = s.pending, []
        self._send(s, pending)

    def _send(self, s: WhipSession, out: list[ServerMessage]) -> None:
        ch = s.channel
        if ch is None or ch.readyState != "open":
            s.pending.extend(out)
            del s.pending[:-MAX_PENDING]
            return
        for m in out:
            ch.send(wire(m, s.fmt))

    def _emit(self, s: WhipSession, out: list[ServerMessage]) -> None:
        if not out:
            return
        self.app.relay(s.room, out)
        frames = self.app.metrics.frames_sent.values
        for m in out:
            if isinstance(m, Mouth):
                frames["publish"] += 1
            elif isinstance(m, Mouths):
                frames["publish"] += len(m.frames)
            elif isinstance(m, Error):
                self.app.metrics.protocol_errors.labels(reason=m.code.value).inc()
                log.info("WHIP session %s: %s: %s", s.sid, m.code.value, m.message)
        self._send(s, out)

    async def _run(self, s: WhipSession) -> None:
        app, proto = self.app, s.proto
        lim, w = app.config.limits, app.config.webrtc
        assert proto.start is not None
        waker = Waker(lim.idle_timeout_s)
        s.waker = waker
        app.publishers.add(waker)
        pcm = MonoPcm(proto.start.sample_rate)
        audio = app.metrics.audio_seconds.values
        reason = EndReason.END
        try:
            track: MediaStreamTrack | None = s.track.result()
            first = True
            while track is not None and proto.state is State.STREAMING:
                recv = track.recv()
                if first:
                    got = await waker.wait(asyncio.wait_for(recv, w.connect_timeout_s))
                    first = False
                else:
                    got = await waker.wait(recv, idle=True)
                if got is None:
                    break
                dropped = shed(track, round(MAX_BEHIND_S / FRAME_S))
                assert isinstance(got, av.AudioFrame)
                data = pcm.push(got)
                if dropped:
                    # The sample clock skips what was dropped: after ``got``, which came
                    # before the dropped frames (a resync before pushing it was undone by
                    # it, and the gap then filled with as much silence as was dropped).
                    pcm.resync()
                    app.metrics.webrtc_dropped_seconds.inc(dropped * FRAME_S)
                for more in drain(track, MAX_PUSH_FRAMES - 1):
                    data += pcm.push(more)
                before = proto.samples
                out = await app.receive(proto, data)
                audio["webrtc"] += (proto.samples - before) / proto.start.sample_rate
                self._emit(s, out)
        except TimeoutError:
            self._emit(
                s,
                [
                    proto.fail(
                        ErrorCode.IDLE_TIMEOUT,
                        f"no audio within webrtc.connect_timeout_s={w.connect_timeout_s:g}",
                    )
                ],
            )
        except MediaStreamError:
            waker.interrupt(Reason.DISCONNECT)
        except Exception:
            log.error("WHIP session %s failed", s.sid, exc_info=True)
            self._emit(s, [proto.fail(ErrorCode.INTERNAL, "internal error")])
        finally:
            why = waker.reason
            if proto.state is State.STREAMING:
                if why is Reason.IDLE:
                    self._emit(
                        s,
                        [
                            proto.fail(
                                ErrorCode.IDLE_TIMEOUT,
                                f"no audio for idle_timeout_s={lim.idle_timeout_s:g}",
                            )
                        ],
                    )
                else:
                    reason = (
                        {
                            Reason.SHUTDOWN: EndReason.SHUTDOWN,
                            Reason.DISCONNECT: EndReason.DISCONNECT,
                        }.get(why, EndReason.END)
                        if why is not None
                        else EndReason.DISCONNECT
                    )
                    self._emit(s, proto.finish(reason))
            if proto.state is State.FAILED:
                reason = EndReason.ERROR
                app.relay(s.room, [Ended(s.sid, proto.frames, proto.samples, reason.value)])
            await self._close(s, reason)
            waker.close()
            app.publishers.discard(waker)

    async def _close(self, s: WhipSession, reason: EndReason) -> None:
        """Let the channel send what it holds, then close the peer (its UDP ports)."""
        ch = s.channel
        if ch is not None and ch.readyState == "open" and reason is not EndReason.DISCONNECT:
            deadline = time.monotonic() + 1.0
            while ch.bufferedAmount > 0 and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
        with contextlib.suppress(Exception):
            await s.pc.close()
        self.sessions.pop(s.resource.rsplit("/", 1)[1], None)
        self.app.release(s.addr)
        self.app.metrics.sessions_active.dec()
        self.app.metrics.webrtc_sessions_active.dec()
        self.app.metrics.webrtc_sessions_ended.labels(reason=reason.value).inc()
        s.ended.set()
        log.debug("WHIP session %s closed (%s)", s.sid, reason.value)

    async def close_all(self) -> None:
        """After shutdown has interrupted the sessions: wait for their tasks (bounded)."""
        tasks = [s.task for s in self.sessions.values() if s.task is not None]
        if tasks:
            await asyncio.wait(tasks, timeout=self.app.config.server.drain_timeout_s)


#: Audio packets aiortc's receiver holds before decoding one (its default is 4: 80 ms of
#: Opus; 1 is the least its jitter buffer allows, a frame being complete only once the
#: next one's first packet is in).
PREFETCH: Final = 1
_JITTER_ATTR: Final = "_RTCRtpReceiver__jitter_buffer"


def low_latency(receiver: Any) -> None:
    """Make an aiortc audio receiver hand packets on after :data:`PREFETCH` more (not 4).

    aiortc has no setting for it; its receiver's jitter buffer is replaced before the
    first packet arrives. Loss of a packet still stalls it until 16 more have come (its
    capacity). An aiortc without that attribute keeps its default (logged once)."""
    old = getattr(receiver, _JITTER_ATTR, None)
    if not isinstance(old, JitterBuffer):
        log.warning("aiortc's receiver has no %s: audio keeps its 80 ms prefetch", _JITTER_ATTR)
        return
    setattr(receiver, _JITTER_ATTR, JitterBuffer(capacity=old.capacity, prefetch=PREFETCH))


def host_addresses(server_host: str, configured: tuple[str, ...]) -> tuple[str, ...]:
    """The addresses ICE gathers on: ``configured``, else ``server.host``'s (all
    interfaces' for a wildcard host, loopback included)."""
    if configured:
        return configured
    if server_host in ("0.0.0.0", "::", ""):
        return ("127.0.0.1", *rtc.local_addresses())
    if server_host == "localhost":
        return ("127.0.0.1",)
    return (server_host,)


async def _discard(request: Request) -> None:
    """Read and drop what is left of a refused request's body (as /v1/analyze does)."""
    stream = getattr(request, "stream", None)
    if isinstance(stream, http.BodyStream) and not stream.done:
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(5.0):
                await stream.discard()
