"""WHIP ingest (``POST /v1/whip``): real aiortc peers on loopback against a real server.

A publication's frames reach the publisher's data channel and a room's WebSocket
subscriber alike; refused offers leave nothing allocated (sessions, tasks, UDP ports);
DELETE, the idle timeout and a peer that vanishes end the session and free it all.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from aiortc import RTCPeerConnection, RTCSessionDescription
from aiortc.mediastreams import MediaStreamError
from srvutil import ahttp, make_config, open_publisher, ws_url
from websockets.asyncio.client import connect

from harness import WAIT
from lipstream import rtc
from lipstream.server.app import App, running
from lipstream.server.auth import Role, make_token
from lipstream.whip_client import PacketTrack, WhipError, encode_opus, publish
from opusutil import (
    KEY_AGREEMENT,
    OTHER_ENCODING_AGREEMENT,
    agreement,
    packet_keys,
    reference_keys,
    to_48k,
)

SECRET = "a-test-secret-of-32-characters!!"


# ------------------------------------------------------------------ helpers


def udp_sockets() -> int:
    """UDP sockets this process holds (its fds that are sockets listed in /proc/net/udp*)."""
    inodes: set[str] = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        m = re.fullmatch(r"socket:\[(\d+)\]", target)
        if m:
            inodes.add(m.group(1))
    n = 0
    for table in ("/proc/self/net/udp", "/proc/self/net/udp6"):
        with open(table) as fh:
            next(fh)
            n += sum(1 for line in fh if line.split()[9] in inodes)
    return n


async def until(cond: Callable[[], bool], what: str | Callable[[], str]) -> None:
    """Wait (bounded by WAIT) for ``cond``; fail naming ``what``."""
    try:
        async with asyncio.timeout(WAIT):
            while not cond():
                await asyncio.sleep(0.02)
    except TimeoutError:
        raise AssertionError(what() if callable(what) else what) from None


def idle_counts(app: App) -> tuple[int, int, int, int]:
    assert app.whip is not None
    return (len(app.whip.sessions), app._sessions_total, udp_sockets(), len(asyncio.all_tasks()))


def back_to_idle(app: App, before: tuple[int, int, int, int]) -> bool:
    """No WHIP session left, the same sessions counted, and no more UDP sockets or tasks
    than before (a task still finishing when ``before`` was taken may be gone since)."""
    now = idle_counts(app)
    return now[:2] == before[:2] and now[2] <= before[2] and now[3] <= before[3]


def _tasks() -> list[str]:
    return sorted(str(t.get_coro()).split(" at ")[0] for t in asyncio.all_tasks())


def url(app: App) -> str:
    return f"http://127.0.0.1:{app.port}/v1/whip"


async def offer(*kinds: str, channel: bool = True) -> tuple[RTCPeerConnection, str]:
    """A real aiortc offer with one sendonly transceiver per kind (and a data channel)."""
    pc = RTCPeerConnection(rtc.ice_servers(()))
    for k in kinds:
        pc.addTransceiver(k, direction="sendonly")
    if channel:
        pc.createDataChannel("lipstream")
    with rtc.host_addresses(("127.0.0.1",)):
        await pc.setLocalDescription(await pc.createOffer())
    return pc, pc.localDescription.sdp


async def post(
    app: App, sdp: str | bytes, query: str = "", **headers: str
) -> tuple[int, dict[str, Any] | str, dict[str, str]]:
    h = {"Content-Type": "application/sdp", **headers}
    body = sdp.encode() if isinstance(sdp, str) else sdp
    status, raw, rh = await ahttp(app, f"/v1/whip{query}", method="POST", body=body, headers=h)
    if rh.get("Content-Type", "").startswith("application/json"):
        return status, json.loads(raw), rh
    return status, raw.decode(), rh


@pytest.fixture
async def small_app() -> AsyncIterator[App]:
    cfg = make_config(limits={"idle_timeout_s": 1.0}, webrtc={"connect_timeout_s": 3.0})
    async with running(cfg) as a:
        yield a


async def collect_room(app: App, room: str, into: list[dict[str, Any]]) -> None:
    async with connect(ws_url(app, f"/v1/subscribe?room={room}&format=json")) as ws:
        into.append(json.loads(await ws.recv()))
        async for m in ws:
            d = json.loads(m)
            into.append(d)
            if d["type"] == "ended":
                return


# ------------------------------------------------------------------ a publication


async def test_frames_on_the_data_channel_and_at_a_room_subscriber(
    app: App, speech: tuple[np.ndarray, int], tmp_path: Path
) -> None:
    x, sr = speech
    x48 = to_48k(x, sr)
    before = idle_counts(app)
    room: list[dict[str, Any]] = []
    sub = asyncio.ensure_future(collect_room(app, "stage", room))
    await until(lambda: len(room) == 1, "subscribed")
    result = await publish(
        url(app), x48, bitrate=32000, settings={"room": "stage", "format": "json", "fps": "24"}
    )
    async with asyncio.timeout(WAIT):
        await sub
    assert result.started is not None and result.started.sample_rate == 48000
    assert result.started.room == "stage" and result.started.fps == 24
    assert result.ended is not None and result.ended.reason == "end"
    frames = [m.frame_dict() for m in result.frames]
    assert [f["frame"] for f in frames] == list(range(len(frames)))
    assert result.ended.frames == len(frames)
    # The room gets exactly what the publisher got: started, every frame, ended.
    kinds = [m["type"] for m in room]
    assert kinds[:2] == ["subscribed", "started"] and kinds[-1] == "ended"
    relayed = [{k: v for k, v in m.items() if k not in ("type", "session")} for m in room]
    assert relayed[2:-1] == frames
    assert room[-1]["reason"] == "end" and room[-1]["frames"] == len(frames)
    # The same bitstream: the PCM decoded from the packets the client sent.
    ref = packet_keys(result.packets, 48000, tmp_path)
    share, _ = agreement([f["key"] for f in frames], ref)
    assert share >= KEY_AGREEMENT, f"keys agree on {share:.1%} of {len(ref)} frames"
    # The packets carry this speech: against another encoding of it (opusenc).
    other, _ = agreement([f["key"] for f in frames], reference_keys(x48, 32000, 48000, tmp_path))
    assert other >= OTHER_ENCODING_AGREEMENT, f"keys agree with opusenc's on {other:.1%}"
    await until(
        lambda: back_to_idle(app, before),
        lambda: f"back to idle {before}: {idle_counts(app)} {_tasks()}",
    )
    assert app.registry.get_sample_value("lipstream_whip_requests_total", {"status": "201"}) == 1.0
    assert (
        app.registry.get_sample_value("lipstream_webrtc_sessions_ended_total", {"reason": "end"})
        == 1.0
    )
    assert app.registry.get_sample_value("lipstream_webrtc_sessions_active") == 0.0
    assert app.registry.get_sample_value("lipstream_audio_seconds_total", {"source": "live"}) == 0


async def test_a_session_behind_pushes_what_queued_up_and_its_frames_do_not_change(
    app: App, speech: tuple[np.ndarray, int], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Each engine push takes 100 ms here (5 packets' worth): the frames aiortc decoded
    # meanwhile go in the next push together (server/whip.py drain), not one per push
    # (which would leave the session ever further behind), and the engine being
    # chunk-invariant, the frames are those of the same bitstream analysed whole.
    x, sr = speech
    pushes: list[int] = []
    receive = app.receive

    async def slow(proto: Any, data: str | bytes) -> Any:
        pushes.append(len(data))
        await asyncio.sleep(0.1)
        return await receive(proto, data)

    monkeypatch.setattr(app, "receive", slow)
    result = await publish(url(app), to_48k(x[: 3 * sr], sr), settings={"format": "json"})
    assert result.ended is not None and result.ended.reason == "end"
    packet_bytes = 2 * 960  # one 20 ms packet, mono s16le at 48 kHz
    assert max(pushes) >= 3 * packet_bytes, pushes
    assert len(pushes) < len(result.packets) / 2, (len(pushes), len(result.packets))
    assert app.registry.get_sample_value("lipstream_webrtc_dropped_seconds_total") == 0.0
    frames = [m.frame_dict() for m in result.frames]
    assert [f["frame"] for f in frames] == list(range(len(frames)))
    share, _ = agreement([f["key"] for f in frames], packet_keys(result.packets, 48000, tmp_path))
    assert share >= KEY_AGREEMENT, f"keys agree on {share:.1%} of {len(frames)} frames"


async def test_audio_shed_by_a_session_behind_is_not_analysed_as_silence(
    app: App, speech: tuple[np.ndarray, int], monkeypatch: pytest.MonkeyPatch
) -> None:
    # One push stalls 3.5 s: over MAX_BEHIND_S (2 s) queues up and the oldest is shed.
    # The shed audio is skipped, not filled with as much silence (the clock is resynced
    # after the frame received before it), so what the session analysed is what it kept.
    x, sr = speech
    receive = app.receive
    stalled: list[bool] = []

    async def stall_once(proto: Any, data: str | bytes) -> Any:
        if not stalled:
            stalled.append(True)
            await asyncio.sleep(3.5)
        return await receive(proto, data)

    monkeypatch.setattr(app, "receive", stall_once)
    x48 = np.tile(to_48k(x, sr), 3)[: 6 * 48000]
    result = await publish(url(app), x48, settings={"format": "json"})
    dropped = app.registry.get_sample_value("lipstream_webrtc_dropped_seconds_total")
    assert dropped is not None and dropped >= 1.0, dropped
    assert result.ended is not None
    sent = len(result.packets) * 960 / 48000
    analysed = result.ended.samples / 48000
    assert analysed <= sent - dropped + 0.1, (sent, dropped, analysed)


async def test_msgpack_and_16k_and_tuning_from_the_query(
    app: App, speech: tuple[np.ndarray, int]
) -> None:
    x, sr = speech
    result = await publish(
        url(app),
        to_48k(x[:sr], sr),
        settings={"sample_rate": "16000", "outputs": "key,viseme", "smoothing": "9"},
    )
    assert result.started is not None and result.started.sample_rate == 16000
    assert result.started.tuning is not None and result.started.tuning["smoothing"] == 9
    assert result.started.format == "msgpack" and result.frames
    assert set(result.frames[0].fields) == {"key", "viseme"}


async def test_a_video_track_beside_the_audio_is_declined(
    app: App, speech: tuple[np.ndarray, int]
) -> None:
    """OBS Studio's WHIP output offers video too: the answer declines it (inactive)."""
    x, sr = speech
    pc = RTCPeerConnection(rtc.ice_servers(()))
    track = HoldingTrack(encode_opus(to_48k(x[: sr // 2], sr), 32000))
    pc.addTransceiver(track, direction="sendonly")
    pc.addTransceiver("video", direction="sendonly")
    got: list[str | bytes] = []
    pc.createDataChannel("lipstream").on("message", got.append)
    with rtc.host_addresses(("127.0.0.1",)):
        await pc.setLocalDescription(await pc.createOffer())
    status, answer, headers = await post(app, pc.localDescription.sdp, "?format=json")
    assert status == 201 and isinstance(answer, str), answer
    video = answer.split("m=video", 1)[1].split("m=", 1)[0]
    assert "a=inactive" in video, video
    await pc.setRemoteDescription(RTCSessionDescription(answer, "answer"))
    await until(lambda: any('"mouth"' in str(m) for m in got), "frames on the channel")
    assert (await ahttp(app, headers["Location"], method="DELETE"))[0] == 200
    await until(lambda: any('"ended"' in str(m) for m in got), "ended on the channel")
    await pc.close()


# ------------------------------------------------------------------ refusals


def strip_opus(sdp: str) -> str:
    """The offer with Opus taken out of its audio m= line (PCMU, PCMA, G722 stay)."""
    pt = re.search(r"a=rtpmap:(\d+) opus/48000/2", sdp, re.IGNORECASE)
    assert pt
    n = pt.group(1)
    sdp = re.sub(rf"^a=(rtpmap|fmtp|rtcp-fb):{n} .*\r?\n", "", sdp, flags=re.MULTILINE)
    return re.sub(
        r"^(m=audio \d+ \S+)((?: \d+)*)",
        lambda m: m.group(1) + " ".join([""] + [p for p in m.group(2).split() if p != n]),
        sdp,
        flags=re.MULTILINE,
    )


@pytest.mark.parametrize(
    ("case", "status", "code", "says"),
    [
        ("no audio", 400, "bad_offer", "no audio track"),
        ("video only", 400, "bad_offer", "no audio track (its m= sections: ['video'"),
        ("2 videos", 400, "bad_offer", "has 2 video tracks; at most one"),
        ("no opus", 400, "bad_offer", "offers no Opus (it offers ['G722', 'PCMU', 'PCMA'])"),
        ("10 tracks", 400, "bad_offer", "has 11 m= sections"),
        ("text", 400, "bad_offer", "a text m= section is not accepted"),
        ("1 MB", 413, "too_big", "at most max_sdp_bytes=16384"),
        ("not sdp", 400, "bad_offer", "no m= section"),
        ("not utf-8", 400, "bad_offer", "not UTF-8"),
        ("json body", 415, "bad_offer", "send the offer as application/sdp"),
        ("empty", 400, "bad_offer", "empty body"),
    ],
)
async def test_a_bad_offer_is_refused_and_nothing_stays_allocated(
    app: App, case: str, status: int, code: str, says: str
) -> None:
    kinds = {
        "no audio": (),
        "video only": ("video",),
        "2 videos": ("audio", "video", "video"),
        "10 tracks": ("audio",) * 10,
    }.get(case, ("audio",))
    pc, sdp = await offer(*kinds)
    await pc.close()
    before = idle_counts(app)
    body: str | bytes = sdp
    headers: dict[str, str] = {}
    if case == "no opus":
        body = strip_opus(sdp)
    elif case == "text":
        body = sdp + "m=text 9 UDP/TLS/RTP/SAVPF 100\r\na=mid:9\r\n"
    elif case == "1 MB":
        body = sdp + "a=x-padding:" + "x" * (1 << 20) + "\r\n"
    elif case == "not sdp":
        body = "hello, this is not SDP"
    elif case == "not utf-8":
        body = b"v=0\r\n\xff\xfe\r\n"
    elif case == "json body":
        headers["Content-Type"] = "application/json"
    elif case == "empty":
        body = b""
    got, err, _ = await post(app, body, **headers)
    assert got == status, (got, err)
    assert isinstance(err, dict) and err["error"]["code"] == code, err
    assert says in err["error"]["message"], err
    assert "Traceback" not in err["error"]["message"]
    # (The HTTP connection's own task may take a moment to go.)
    await until(lambda: back_to_idle(app, before), lambda: f"idle {before}: {_tasks()}")
    assert (
        app.registry.get_sample_value("lipstream_whip_requests_total", {"status": str(status)})
        == 1.0
    )


@pytest.mark.parametrize(
    ("query", "code", "says"),
    [
        ("?fps=7", "bad_settings", "fps=7"),
        ("?gender=robot", "bad_settings", "robot"),
        ("?outputs=key,teeth", "bad_settings", "teeth"),
        ("?sample_rate=44100", "bad_settings", "sample_rate='44100' not in (48000, 16000)"),
        ("?tau1=7", "bad_settings", "tau1"),
        ("?colour=blue", "malformed", "unknown query parameter(s) ['colour']"),
        ("?fps=24&fps=30", "malformed", "'fps' given 2 times"),
        ("?room=no%20spaces", "malformed", "room='no spaces'"),
    ],
)
async def test_bad_settings_in_the_query_are_refused_by_starts_own_checks(
    app: App, query: str, code: str, says: str
) -> None:
    pc, sdp = await offer("audio")
    await pc.close()
    before = idle_counts(app)
    status, err, _ = await post(app, sdp, query)
    assert status == 400 and isinstance(err, dict), (status, err)
    assert err["error"]["code"] == code and says in err["error"]["message"], err
    await until(lambda: back_to_idle(app, before), lambda: f"idle {before}: {_tasks()}")


async def test_the_same_tokens_and_session_limits_as_the_websocket() -> None:
    cfg = make_config(auth={"secret": SECRET}, limits={"max_sessions": 1})
    async with running(cfg) as app:
        pc, sdp = await offer("audio")
        await pc.close()
        status, err, _ = await post(app, sdp, "?room=r")
        assert status == 401 and isinstance(err, dict) and err["error"]["code"] == "unauthorized"
        sub = make_token(SECRET, room="r", role=Role.SUBSCRIBE, ttl_s=60)
        status, err, _ = await post(app, sdp, "?room=r", Authorization=f"Bearer {sub}")
        assert status == 403, err
        token = make_token(SECRET, room="r", role=Role.PUBLISH, ttl_s=60)
        # A WebSocket publisher takes the one session the server allows.
        async with connect(ws_url(app, f"/v1/publish?room=r&token={token}")) as ws:
            await ws.send(json.dumps({"type": "start", "v": 1, "sample_rate": 16000}))
            assert json.loads(await ws.recv())["type"] == "started"
            status, err, _ = await post(app, sdp, "?room=r", Authorization=f"Bearer {token}")
            assert status == 503 and isinstance(err, dict), err
            assert err["error"]["code"] == "capacity" and "server" in err["error"]["message"]
        await until(lambda: app._sessions_total == 0, "the WebSocket session is over")
        x = np.zeros(48000 // 2, np.int16)
        result = await publish(url(app), x, settings={"room": "r"}, token=token)
        assert result.ended is not None and result.ended.reason == "end"


# ------------------------------------------------------------------ the resource


async def test_delete_ends_the_session_and_patch_is_not_supported(
    app: App, speech: tuple[np.ndarray, int]
) -> None:
    x, sr = speech
    pc = RTCPeerConnection(rtc.ice_servers(()))
    track = HoldingTrack(encode_opus(to_48k(x[: sr // 2], sr), 32000))
    pc.addTransceiver(track, direction="sendonly")
    channel = pc.createDataChannel("lipstream")
    got: list[str | bytes] = []
    channel.on("message", got.append)
    before = idle_counts(app)
    room: list[dict[str, Any]] = []
    sub = asyncio.ensure_future(collect_room(app, "del", room))
    await until(lambda: len(room) == 1, "subscribed")
    with rtc.host_addresses(("127.0.0.1",)):
        await pc.setLocalDescription(await pc.createOffer())
    status, answer, headers = await post(app, pc.localDescription.sdp, "?room=del&format=json")
    assert status == 201 and isinstance(answer, str), answer
    assert headers["Content-Type"] == "application/sdp"
    location = headers["Location"]
    assert re.fullmatch(r"/v1/whip/[0-9a-f]{32}", location), location
    await pc.setRemoteDescription(RTCSessionDescription(answer, "answer"))
    await until(lambda: track.held.is_set(), "every packet sent")
    await until(lambda: any('"mouth"' in str(m) for m in got), "frames on the channel")
    status, err, _ = await ahttp(
        app,
        location,
        method="PATCH",
        body=b"a=candidate:x\r\n",
        headers={"Content-Type": "application/trickle-ice-sdpfrag"},
    )
    assert status == 405 and b"trickle ICE" in err, err
    assert (await ahttp(app, location, method="GET"))[0] == 405
    status, _, _ = await ahttp(app, location, method="DELETE")
    assert status == 200
    async with asyncio.timeout(WAIT):
        await sub
    assert room[-1]["type"] == "ended" and room[-1]["reason"] == "end", room[-1]
    await until(lambda: any('"ended"' in str(m) for m in got), "ended on the channel")
    ended = json.loads(next(m for m in got if '"ended"' in str(m)))
    assert ended["reason"] == "end" and ended["frames"] == room[-1]["frames"]
    assert (await ahttp(app, location, method="DELETE"))[0] == 404
    await pc.close()
    await until(
        lambda: back_to_idle(app, before),
        lambda: f"back to idle {before}: {idle_counts(app)} {_tasks()}",
    )


class HoldingTrack(PacketTrack):
    """Sends its packets, then nothing: the track stays live (a muted microphone)."""

    def __init__(self, packets: list[bytes]) -> None:
        super().__init__(packets)
        self.held = asyncio.Event()

    async def recv(self) -> Any:
        if self._i >= len(self._packets):
            self.held.set()
            await asyncio.Event().wait()  # forever, until the connection closes
            raise MediaStreamError
        return await super().recv()


async def start_peer(
    app: App, packets: list[bytes], query: str
) -> tuple[RTCPeerConnection, HoldingTrack, list[str | bytes]]:
    pc = RTCPeerConnection(rtc.ice_servers(()))
    track = HoldingTrack(packets)
    pc.addTransceiver(track, direction="sendonly")
    channel = pc.createDataChannel("lipstream")
    got: list[str | bytes] = []
    channel.on("message", got.append)
    with rtc.host_addresses(("127.0.0.1",)):
        await pc.setLocalDescription(await pc.createOffer())
    status, answer, _ = await post(app, pc.localDescription.sdp, query)
    assert status == 201 and isinstance(answer, str), answer
    await pc.setRemoteDescription(RTCSessionDescription(answer, "answer"))
    return pc, track, got


async def test_a_peer_that_goes_silent_is_ended_by_the_idle_timeout(
    small_app: App, speech: tuple[np.ndarray, int]
) -> None:
    app = small_app
    x, sr = speech
    before = idle_counts(app)
    room: list[dict[str, Any]] = []
    sub = asyncio.ensure_future(collect_room(app, "idle", room))
    await until(lambda: len(room) == 1, "subscribed")
    pc, _track, got = await start_peer(
        app, encode_opus(to_48k(x[: sr // 2], sr), 32000), "?room=idle&format=json"
    )
    async with asyncio.timeout(WAIT):
        await sub
    assert room[-1]["type"] == "ended" and room[-1]["reason"] == "error", room[-1]
    errors = [json.loads(m) for m in got if '"error"' in str(m)]
    assert errors and errors[0]["code"] == "idle_timeout", got[-3:]
    assert "idle_timeout_s=1" in errors[0]["message"]
    await pc.close()
    await until(
        lambda: back_to_idle(app, before),
        lambda: f"back to idle {before}: {idle_counts(app)} {_tasks()}",
    )
    assert (
        app.registry.get_sample_value("lipstream_webrtc_sessions_ended_total", {"reason": "error"})
        == 1.0
    )


async def test_a_peer_that_vanishes_without_delete_leaks_nothing(
    small_app: App, speech: tuple[np.ndarray, int]
) -> None:
    app = small_app
    x, sr = speech
    before = idle_counts(app)
    room: list[dict[str, Any]] = []
    sub = asyncio.ensure_future(collect_room(app, "gone", room))
    await until(lambda: len(room) == 1, "subscribed")
    pc, _track, _got = await start_peer(
        app, encode_opus(to_48k(x[:sr], sr), 32000), "?room=gone&format=json"
    )
    await until(lambda: len(room) > 5, "frames in the room")
    # The peer vanishes: its UDP sockets shut with no DTLS alert, no SCTP abort, no
    # DELETE (a browser tab killed, a laptop off the network).
    for t in pc.getTransceivers():
        gatherer = t.sender.transport.transport.iceGatherer
        for p in gatherer._connection._protocols:
            p.transport.abort()
    async with asyncio.timeout(WAIT):
        await sub
    assert room[-1]["type"] == "ended" and room[-1]["reason"] == "error", room[-1]
    await until(lambda: idle_counts(app)[:2] == before[:2], "the session is gone")
    await pc.close()
    await until(
        lambda: back_to_idle(app, before),
        lambda: f"back to idle {before}: {idle_counts(app)} {_tasks()}",
    )


async def test_a_peer_that_never_connects_is_closed(small_app: App) -> None:
    app = small_app
    before = idle_counts(app)
    pc, sdp = await offer("audio")
    status, _answer, _ = await post(app, sdp)
    assert status == 201
    await pc.close()  # never applies the answer: no ICE, no DTLS
    assert app.whip is not None and len(app.whip.sessions) == 1
    await until(
        lambda: back_to_idle(app, before),
        lambda: f"back to idle {before}: {idle_counts(app)} {_tasks()}",
    )


async def test_shutdown_ends_whip_sessions(speech: tuple[np.ndarray, int]) -> None:
    x, sr = speech
    async with running(make_config()) as app:
        room: list[dict[str, Any]] = []
        sub = asyncio.ensure_future(collect_room(app, "bye", room))
        await until(lambda: len(room) == 1, "subscribed")
        pc, track, _got = await start_peer(
            app, encode_opus(to_48k(x[:sr], sr), 32000), "?room=bye&format=json"
        )
        await until(lambda: track.held.is_set(), "every packet sent")
        await app.shutdown()
        async with asyncio.timeout(WAIT):
            await sub
        assert room[-1]["type"] == "ended" and room[-1]["reason"] == "shutdown", room[-1]
        await pc.close()
        assert app.whip is not None and not app.whip.sessions


async def test_whip_off_opens_no_port() -> None:
    async with running(make_config(webrtc={"enabled": False})) as app:
        pc, sdp = await offer("audio")
        await pc.close()
        status, err, _ = await post(app, sdp)
        assert status == 404, err


async def test_an_open_websocket_session_is_untouched_by_refused_offers(app: App) -> None:
    ws = await open_publisher(app, format="json")
    await post(app, "garbage")
    await ws.send(bytes(3200))
    await ws.send(json.dumps({"type": "end"}))
    async with asyncio.timeout(WAIT):
        msgs = [json.loads(m) async for m in ws]
    assert msgs[-1]["type"] == "ended"


def test_whip_error_names_the_status() -> None:
    e = WhipError(400, "bad_offer", "x")
    assert str(e) == "400 bad_offer: x"


# ------------------------------------------------------------------ pieces


def test_gaps_in_the_rtp_timestamps_become_silence_and_shed_audio_does_not() -> None:
    import fractions

    import av

    from lipstream.server.whip import MonoPcm

    def frame(pts: int) -> av.AudioFrame:
        f = av.AudioFrame.from_ndarray(
            np.full((1, 1920), 1000, np.int16), format="s16", layout="stereo"
        )
        f.sample_rate = 48000
        f.pts = pts
        f.time_base = fractions.Fraction(1, 48000)
        return f

    pcm = MonoPcm(48000)
    n0 = len(pcm.push(frame(0)))
    n1 = len(pcm.push(frame(960)))
    gap = len(pcm.push(frame(960 * 3)))  # one 20 ms packet missing
    assert gap - n1 == 2 * 960, (n0, n1, gap)
    pcm.resync()
    assert len(pcm.push(frame(960 * 10))) == n1  # dropped on purpose: not filled


def test_drain_takes_what_is_queued_up_to_its_bound_and_leaves_the_end_marker() -> None:
    from lipstream.server.whip import drain

    class Track:
        def __init__(self) -> None:
            self._queue: asyncio.Queue[Any] = asyncio.Queue()

    t = Track()
    assert drain(t, 24) == []
    for i in range(30):
        t._queue.put_nowait(i)
    assert drain(t, 24) == list(range(24)) and t._queue.qsize() == 6
    t._queue.put_nowait(None)
    assert drain(t, 24) == list(range(24, 30)) and t._queue.get_nowait() is None
    assert drain(object(), 24) == []


def test_shed_drops_the_oldest_and_keeps_the_end_marker() -> None:
    from lipstream.server.whip import shed

    class Track:
        def __init__(self) -> None:
            self._queue: asyncio.Queue[Any] = asyncio.Queue()

    t = Track()
    for i in range(80):
        t._queue.put_nowait(i)
    assert shed(t, 50) == 30 and t._queue.qsize() == 50 and t._queue.get_nowait() == 30
    t2 = Track()
    for i in range(3):
        t2._queue.put_nowait(i)
    t2._queue.put_nowait(None)
    assert shed(t2, 0) == 3 and t2._queue.get_nowait() is None
    assert shed(object(), 0) == 0
