"""Opus over the WebSocket (``"encoding": "opus"``): one packet per binary message,
decoded by libopus in the server; the engine sees PCM (PROTOCOL.md §Audio, Opus)."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest
from srvutil import start_msg, until_closed, ws_url
from websockets.asyncio.client import connect

from harness import WAIT
from lipstream.core.protocol import ErrorCode, PublishProtocol
from lipstream.server.app import App
from opusutil import (
    KEY_AGREEMENT,
    OTHER_ENCODING_AGREEMENT,
    agreement,
    opus_packets,
    packet_keys,
    reference_keys,
    to_48k,
)


async def stream_opus(app: App, packets: list[bytes], rate: int) -> tuple[list[dict], list]:
    """Publish ``packets``; (every mouth frame, the other messages) until the close."""
    async with connect(ws_url(app, "/v1/publish")) as ws:
        await ws.send(start_msg(sample_rate=rate, encoding="opus", format="json"))
        started = json.loads(await ws.recv())
        assert started["type"] == "started" and started["encoding"] == "opus", started
        assert started["sample_rate"] == rate
        for p in packets:
            await ws.send(p)
        await ws.send(json.dumps({"type": "end"}))
        got, code = await until_closed(ws)
    assert code == 1000, (code, got[-1:])
    msgs = [json.loads(m) for m in got]
    return [m for m in msgs if m["type"] == "mouth"], [m for m in msgs if m["type"] != "mouth"]


@pytest.mark.parametrize("rate", [48000, 16000])
@pytest.mark.parametrize("bitrate", [24000, 32000])
async def test_opus_keys_agree_with_analyze_of_the_same_opus(
    app: App, speech: tuple[np.ndarray, int], tmp_path: Path, rate: int, bitrate: int
) -> None:
    x, sr = speech
    x48 = to_48k(x, sr)
    packets = opus_packets(x48, bitrate)
    frames, rest = await stream_opus(app, packets, rate)
    assert rest[-1]["type"] == "ended" and rest[-1]["frames"] == len(frames)
    assert [f["frame"] for f in frames] == list(range(len(frames)))
    # The sample clock counts decoded samples, at the session's rate.
    assert all(f["sample"] == f["frame"] * rate // 24 for f in frames)
    # The same bitstream: the PCM decoded from these packets.
    ref = packet_keys(packets, rate, tmp_path)
    share, _ = agreement([f["key"] for f in frames], ref)
    assert share >= KEY_AGREEMENT, f"keys agree on {share:.1%} of {len(ref)} frames"
    # The packets carry this speech: against another encoding of it (opusenc).
    other, _ = agreement([f["key"] for f in frames], reference_keys(x48, bitrate, rate, tmp_path))
    assert other >= OTHER_ENCODING_AGREEMENT, f"keys agree with opusenc's on {other:.1%}"


async def test_a_bad_packet_is_bad_audio_and_no_one_else_notices(
    app: App, speech: tuple[np.ndarray, int]
) -> None:
    x, sr = speech
    packets = opus_packets(to_48k(x[: sr // 2], sr), 32000)
    async with (
        connect(ws_url(app, "/v1/publish")) as good,
        connect(ws_url(app, "/v1/publish")) as bad,
    ):
        for ws in (good, bad):
            await ws.send(start_msg(sample_rate=48000, encoding="opus", format="json"))
            assert json.loads(await ws.recv())["type"] == "started"
        await bad.send(packets[0])
        await good.send(packets[0])
        # A TOC byte of a code-3 packet that claims 63 frames of 120 ms: not Opus.
        await bad.send(b"\xff\xff\xff")
        got, code = await until_closed(bad)
        err = json.loads(got[-1])
        assert code == 4422 and err["code"] == "bad_audio", (code, err)
        assert "3 bytes" in err["message"] and "ffffff" in err["message"], err
        assert "avcodec" not in err["message"] and "Errno" not in err["message"]
        for p in packets[1:]:
            await good.send(p)
        await good.send(json.dumps({"type": "end"}))
        got, code = await until_closed(good)
        assert code == 1000 and json.loads(got[-1])["type"] == "ended"


async def test_an_empty_message_is_no_packet(app: App, speech: tuple[np.ndarray, int]) -> None:
    x, sr = speech
    packets = opus_packets(to_48k(x[: sr // 2], sr), 32000)
    with_empty = [p for pair in zip(packets, [b""] * len(packets), strict=True) for p in pair]
    a, _ = await stream_opus(app, packets, 48000)
    b, _ = await stream_opus(app, with_empty, 48000)
    assert [f["key"] for f in a] == [f["key"] for f in b] and len(a) > 0


@pytest.mark.parametrize("rate", [22050, 8000, 44100])
async def test_opus_at_another_rate_is_bad_settings(app: App, rate: int) -> None:
    async with connect(ws_url(app, "/v1/publish")) as ws:
        await ws.send(start_msg(sample_rate=rate, encoding="opus"))
        async with asyncio.timeout(WAIT):
            err = json.loads(await ws.recv())
        assert err["code"] == "bad_settings" and f"sample_rate={rate}" in err["message"], err
        assert "(48000, 16000)" in err["message"]


def test_a_protocol_without_an_opus_decoder_refuses_opus() -> None:
    proto = PublishProtocol("s1")
    out = proto.receive(start_msg(sample_rate=48000, encoding="opus"))
    assert len(out) == 1 and out[0].code is ErrorCode.BAD_SETTINGS  # type: ignore[union-attr]
    assert "encoding='opus' is not available" in out[0].message  # type: ignore[union-attr]
