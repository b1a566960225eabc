"""The reference WHIP client: a file's audio as Opus over WebRTC (aiortc), mouth states
back on the data channel (``lipstream stream FILE --whip URL``; PROTOCOL.md §WHIP).

The audio is encoded here (libopus through PyAV, at ``bitrate``) and handed to aiortc's
sender as ready packets, one per 20 ms, paced at real time: aiortc's own encoder has a
fixed 96 kbit/s, and the bitrate is what a caller compares against.

Order of a publication: offer (one sendonly audio track, one data channel) → ``POST``
→ answer → the channel opens (``started`` first) → the packets, then
:data:`TAIL_PACKETS` of silence → once the frames for all but the last packet have come
back (or none for :data:`QUIET_S`, or a deadline), ``DELETE`` → the server flushes the
last frames and sends ``ended`` on the channel → the peer connection is closed.
"""

from __future__ import annotations

import asyncio
import fractions
import math
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Final
from urllib.parse import urlencode, urljoin, urlsplit

import av
import numpy as np
import numpy.typing as npt
from aiortc import MediaStreamTrack, RTCPeerConnection, RTCSessionDescription
from aiortc.mediastreams import MediaStreamError

from lipstream import rtc
from lipstream.core.errors import LipstreamError
from lipstream.core.protocol import (
    Ended,
    Error,
    Mouth,
    Mouths,
    ServerMessage,
    Started,
    decode_server,
)
from lipstream.core.settings import StreamSettings

#: Opus's clock and the packet duration the client sends.
RATE: Final = 48000
PACKET: Final = 960
#: Packets of silence sent after the audio: they push the last real packets through the
#: receiver's jitter buffer (it hands a packet on once it has seen the next ones).
TAIL_PACKETS: Final = 5
#: After the last packet, how long without a new frame ends the wait for the last
#: frames (the frames of audio the server dropped never come).
QUIET_S: Final = 3.0


class WhipError(LipstreamError):
    """The server refused the offer, or the session failed: the server's code and message."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status, self.code, self.message = status, code, message


def encode_opus(x48: npt.NDArray[np.int16], bitrate: int) -> list[bytes]:
    """int16 mono 48 kHz → 20 ms Opus packets (libopus through PyAV), one per 960 samples."""
    enc = av.CodecContext.create("libopus", "w")
    assert isinstance(enc, av.AudioCodecContext)
    enc.sample_rate = RATE
    enc.layout = "mono"
    enc.format = "s16"
    enc.bit_rate = bitrate
    enc.time_base = fractions.Fraction(1, RATE)
    enc.open()
    x = np.concatenate([x48, np.zeros((-len(x48)) % PACKET, np.int16)])
    out: list[bytes] = []
    for i in range(0, len(x), PACKET):
        f = av.AudioFrame.from_ndarray(x[None, i : i + PACKET], format="s16", layout="mono")
        f.sample_rate = RATE
        f.pts = i
        out += [bytes(p) for p in enc.encode(f)]
    out += [bytes(p) for p in enc.encode(None)]
    return out


def stream_packets(x48: npt.NDArray[np.int16], bitrate: int) -> list[bytes]:
    """What :func:`publish` sends for ``x48``: its packets (:func:`encode_opus`), then
    :data:`TAIL_PACKETS` of silence. libopus is deterministic: the same samples and
    bitrate give the same bytes (a test's reference decodes them: tests/opusutil.py)."""
    packets = encode_opus(x48, bitrate)
    # Silence after the audio (see TAIL_PACKETS), encoded by the same encoder's state
    # would be best; a separate one's silence decodes to silence all the same.
    packets += encode_opus(np.zeros(PACKET * TAIL_PACKETS, np.int16), bitrate)[:TAIL_PACKETS]
    return packets


def file_samples(samples: npt.NDArray[np.float64], sr: int) -> npt.NDArray[np.int16]:
    """A file's samples (float in [-1, 1] at ``sr``, as :func:`lipstream.wavfile.read_wav`
    gives them) → int16 at Opus's 48 kHz (``resample_poly``), as ``stream --whip`` sends."""
    from scipy.signal import resample_poly

    g = math.gcd(RATE, sr)
    x = resample_poly(samples, RATE // g, sr // g) if sr != RATE else samples
    return (np.clip(x, -1.0, 1.0) * 32767).astype(np.int16)


class PacketTrack(MediaStreamTrack):
    """An audio track of ready Opus packets, one every 20 ms of wall time."""

    kind = "audio"

    def __init__(self, packets: Sequence[bytes], realtime: bool = True) -> None:
        super().__init__()
        self._packets = packets
        self._i = 0
        self._t0: float | None = None
        self._realtime = realtime
        self.done = asyncio.Event()
        #: wall time (time.monotonic) each packet was handed to the sender
        self.sent_at: list[float] = []

    async def recv(self) -> av.Packet[Any]:
        if self._i >= len(self._packets):
            self.done.set()
            self.stop()
            raise MediaStreamError
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now
        due = self._t0 + self._i * PACKET / RATE
        if self._realtime and due > now:
            await asyncio.sleep(due - now)
        p = av.Packet(self._packets[self._i])
        p.pts = self._i * PACKET
        p.time_base = fractions.Fraction(1, RATE)
        self._i += 1
        self.sent_at.append(time.monotonic())
        return p


@dataclass
class WhipResult:
    started: Started | None = None
    frames: list[Mouth] = field(default_factory=list)
    ended: Ended | None = None
    location: str | None = None
    #: wall time (time.monotonic) each frame arrived on the data channel
    arrived: list[float] = field(default_factory=list)
    #: the Opus packets handed to the sender, in order (the audio's, then the silence
    #: tail): the bitstream the server decoded, for a comparison on the same encoding
    packets: list[bytes] = field(default_factory=list)
    #: UDP payload bytes and datagrams this peer sent and received on its selected ICE
    #: pair (SRTP, SRTCP, DTLS/SCTP, STUN consent checks), read just before it closed
    udp: dict[str, int] = field(default_factory=dict)
    #: wall time (time.monotonic) of each step: ``offer`` (POST sent), ``answer`` (its
    #: response), ``connected`` (the peer connection's state), ``open`` (the channel),
    #: ``first_packet``/``last_packet`` (handed to the sender), ``delete`` (DELETE
    #: sent), ``deleted`` (its response), ``ended`` (the message)
    times: dict[str, float] = field(default_factory=dict)
    #: how late (s) each packet was handed to the sender against its real-time schedule
    #: (the first packet's time + 20 ms a packet): the client's own lag
    send_lag: list[float] = field(default_factory=list)


def _http(
    url: str, method: str, body: bytes | None, headers: dict[str, str], timeout: float
) -> tuple[int, bytes, dict[str, str]]:
    req = urllib.request.Request(url, data=body, method=method, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, r.read(), dict(r.headers)
    except urllib.error.HTTPError as e:
        return e.code, e.read(), dict(e.headers)


async def _http_async(
    url: str, method: str, body: bytes | None, headers: dict[str, str], timeout: float
) -> tuple[int, bytes, dict[str, str]]:
    """:func:`_http` on a thread of its own, not asyncio's default pool: that pool has
    min(32, cores + 4) threads (6 on two cores), so N publishers in one process would
    queue their POSTs and DELETEs (each DELETE waits for its session's end) behind each
    other. A thread a request costs little next to a peer connection."""
    loop = asyncio.get_running_loop()
    fut: asyncio.Future[tuple[int, bytes, dict[str, str]]] = loop.create_future()

    def settle(r: tuple[int, bytes, dict[str, str]] | None, err: BaseException | None) -> None:
        if fut.done():
            return
        if err is not None:
            fut.set_exception(err)
        else:
            assert r is not None
            fut.set_result(r)

    def run() -> None:
        try:
            r = _http(url, method, body, headers, timeout)
        except BaseException as e:  # handed to the awaiting task
            loop.call_soon_threadsafe(settle, None, e)
        else:
            loop.call_soon_threadsafe(settle, r, None)

    threading.Thread(target=run, name=f"whip-{method.lower()}", daemon=True).start()
    return await fut


def _refusal(status: int, body: bytes) -> WhipError:
    import json

    try:
        err = json.loads(body)["error"]
        return WhipError(status, str(err["code"]), str(err["message"]))
    except (ValueError, KeyError, TypeError):
        return WhipError(status, "http", body[:200].decode("utf-8", "replace"))


def ice_addresses(url: str) -> tuple[str, ...] | None:
    """Host addresses for a server at ``url``: loopback for a loopback server (aioice
    leaves loopback out by itself), else aioice's own choice (None)."""
    host = urlsplit(url).hostname or ""
    return ("127.0.0.1",) if host in ("127.0.0.1", "localhost") else None


async def publish(
    url: str,
    samples: npt.NDArray[np.int16],
    *,
    bitrate: int = 32000,
    settings: StreamSettings | dict[str, str] | None = None,
    token: str | None = None,
    realtime: bool = True,
    timeout: float = 20.0,
    on_message: Callable[[ServerMessage], None] | None = None,
    result: WhipResult | None = None,
    packets: Sequence[bytes] | None = None,
) -> WhipResult:
    """Publish int16 mono 48 kHz ``samples`` to the WHIP endpoint ``url``.

    Args:
        url: ``http://host:port/v1/whip``.
        settings: the stream's :class:`~lipstream.core.settings.StreamSettings` (sent as
            the query ``/v1/whip`` reads back as them), or query parameters themselves
            (``start``'s names: ``fps``, ``outputs`` …, ``room``).
        timeout: bound of each wait (the answer, the channel, the last frames; the
            packets get their own duration on top).
        result: filled in place of a new one (a caller keeps what was measured when
            the publication fails).
        packets: what :func:`stream_packets` gives for ``samples`` and ``bitrate``,
            when the caller has them already (encoding blocks the event loop: many
            publishers in one process encode once).
    """
    if packets is None:
        packets = stream_packets(samples, bitrate)
    track = PacketTrack(packets, realtime)
    pc = RTCPeerConnection(rtc.ice_servers(()))
    result = result if result is not None else WhipResult()
    result.packets = list(packets)
    opened = asyncio.Event()
    finished = asyncio.Event()
    failure: list[WhipError] = []

    pc.addTransceiver(track, direction="sendonly")
    channel = pc.createDataChannel("lipstream")

    @channel.on("open")
    def _open() -> None:
        result.times["open"] = time.monotonic()
        opened.set()

    @pc.on("connectionstatechange")
    def _state() -> None:
        if pc.connectionState == "connected":
            result.times.setdefault("connected", time.monotonic())

    @channel.on("message")
    def _message(data: str | bytes) -> None:
        m = decode_server(data)
        if on_message is not None:
            on_message(m)
        if isinstance(m, Started):
            result.started = m
        elif isinstance(m, Mouth):
            result.frames.append(m)
            result.arrived.append(time.monotonic())
        elif isinstance(m, Mouths):
            result.frames.extend(m.frames)
            result.arrived.extend([time.monotonic()] * len(m.frames))
        elif isinstance(m, Ended):
            result.ended = m
            result.times["ended"] = time.monotonic()
            finished.set()
        elif isinstance(m, Error):
            failure.append(WhipError(0, m.code.value, m.message))
            finished.set()

    headers = {"Content-Type": "application/sdp"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    if isinstance(settings, StreamSettings):
        settings = settings.to_query()
    target = url + ("?" + urlencode(settings) if settings else "")
    try:
        addrs = ice_addresses(url)
        if addrs is None:
            await pc.setLocalDescription(await pc.createOffer())
        else:
            with rtc.host_addresses(addrs):
                await pc.setLocalDescription(await pc.createOffer())
        result.times["offer"] = time.monotonic()
        status, body, rh = await _http_async(
            target, "POST", pc.localDescription.sdp.encode(), headers, timeout
        )
        result.times["answer"] = time.monotonic()
        if status != 201:
            raise _refusal(status, body)
        location = urljoin(url, rh.get("Location", ""))
        result.location = location
        await pc.setRemoteDescription(RTCSessionDescription(body.decode(), "answer"))
        async with asyncio.timeout(timeout):
            await opened.wait()
        # The audio plays in real time: its own length, and the usual bound after it.
        playing = len(packets) * PACKET / RATE if realtime else 0.0
        async with asyncio.timeout(playing + timeout):
            await track.done.wait()
        async with asyncio.timeout(timeout):
            # Every packet is sent; the server decodes all but the last (its jitter buffer
            # hands a packet on when the next one is in): wait for the frames of those.
            # (Frames come 2000 samples apart at 48 kHz and 24 fps, so the last packet or
            # two of the silence tail may still be on their way: `ended.samples` can vary
            # by a packet from run to run; the file's own frames do not.)
            # A server that fell behind may have dropped audio (it sheds what is over
            # 2 s late), whose frames never come: stop once none has come for
            # QUIET_S, rather than at the deadline.
            want = _frames_for((len(packets) - 1) * PACKET, result)
            last = (len(result.frames), time.monotonic())
            while len(result.frames) < want and not finished.is_set():
                await asyncio.sleep(0.02)
                if len(result.frames) != last[0]:
                    last = (len(result.frames), time.monotonic())
                elif time.monotonic() - last[1] > QUIET_S:
                    break
        dh = {"Authorization": f"Bearer {token}"} if token else {}
        result.times["delete"] = time.monotonic()
        status, body, _ = await _http_async(location, "DELETE", None, dh, timeout)
        result.times["deleted"] = time.monotonic()
        if status != 200:
            raise _refusal(status, body)
        async with asyncio.timeout(timeout):
            await finished.wait()
        if failure:
            raise failure[0]
        result.udp = _udp_stats(pc)
        return result
    finally:
        if track.sent_at:
            t0 = track.sent_at[0]
            result.times["first_packet"], result.times["last_packet"] = t0, track.sent_at[-1]
            result.send_lag = [t - t0 - i * PACKET / RATE for i, t in enumerate(track.sent_at)]
        await pc.close()


def _udp_stats(pc: RTCPeerConnection) -> dict[str, int]:
    """Every ICE pair's counters (aioice's statistics; with BUNDLE one pair carries the
    media, the others at most a few checks)."""
    out = {"bytes_sent": 0, "packets_sent": 0, "bytes_received": 0, "packets_received": 0}
    seen: set[int] = set()
    for t in pc.getTransceivers():
        ice = t.sender.transport.transport if t.sender.transport is not None else None
        if ice is None or id(ice) in seen:
            continue
        seen.add(id(ice))
        for st in ice.iceGatherer._connection.get_statistics():
            for k in out:
                out[k] += int(getattr(st, k))
    return out


def _frames_for(n48: int, result: WhipResult) -> int:
    """Frames the server decides for ``n48`` samples at 48 kHz before it is told the end."""
    s = result.started
    if s is None or s.latency_samples is None:
        return 0
    n = n48 * s.sample_rate // RATE - s.latency_samples
    # Frame f (at sample floor(f·rate/fps)) is decided once the latency after it is in.
    return 0 if n < 0 else n * s.fps // s.sample_rate + 1
