"""End to end: ``lipstream stream FILE --whip URL`` against a ``lipstream serve`` child,
with a room subscriber (``lipstream subscribe``) beside it: Opus over WebRTC in, the
analyze JSON out, the room sees the same frames, and the keys agree with ``lipstream
analyze`` of the same audio passed through Opus at the same bitrate."""

from __future__ import annotations

import asyncio
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "server"))

from srvutil import run_cli, start_server
from websockets.asyncio.client import connect

from harness import WAIT, astop
from lipstream.wavfile import read_wav
from lipstream.whip_client import file_samples, stream_packets
from opusutil import (
    KEY_AGREEMENT,
    OTHER_ENCODING_AGREEMENT,
    agreement,
    packet_keys,
    reference_keys,
    to_48k,
)


async def test_stream_whip_publishes_a_file_over_webrtc(speech_path: Path, tmp_path: Path) -> None:
    server, port = await start_server("--log-level", "warning")
    try:
        async with connect(f"ws://127.0.0.1:{port}/v1/subscribe?room=cli&format=json") as sub:
            assert json.loads(await sub.recv())["type"] == "subscribed"
            out = tmp_path / "out.json"
            code, _, err = await run_cli(
                "stream",
                str(speech_path),
                "--whip",
                f"http://127.0.0.1:{port}/v1/whip",
                "--bitrate",
                "24000",
                "--room",
                "cli",
                "-o",
                str(out),
                stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.PIPE,
            )
            assert code == 0, err
            room: list[dict[str, Any]] = []
            async with asyncio.timeout(WAIT):
                while not room or room[-1]["type"] != "ended":
                    room.append(json.loads(await sub.recv()))
        doc = json.loads(out.read_text())
        frames = doc["frames"]
        assert doc["sample_rate"] == 48000 and doc["fps"] == 24 and frames
        assert [f["frame"] for f in frames] == list(range(len(frames)))
        # The room saw the same frames, then the end.
        assert room[0]["type"] == "started" and room[-1]["reason"] == "end"
        mouths = [m for m in room if m["type"] == "mouth"]
        assert [(m["frame"], m["key"]) for m in mouths] == [(f["frame"], f["key"]) for f in frames]
        # The packets the command sent: its own conversion and encoder (libopus is
        # deterministic: the same samples and bitrate, the same bytes).
        x, sr = read_wav(speech_path)
        packets = stream_packets(file_samples(x, sr), 24000)
        ref = packet_keys(packets, 48000, tmp_path)
        share, _ = agreement([f["key"] for f in frames], ref)
        assert share >= KEY_AGREEMENT, f"keys agree on {share:.1%} of {len(ref)} frames"
        # The packets carry this speech: against another encoding of it (opusenc).
        other, _ = agreement(
            [f["key"] for f in frames], reference_keys(to_48k(x, sr), 24000, 48000, tmp_path)
        )
        assert other >= OTHER_ENCODING_AGREEMENT, f"keys agree with opusenc's on {other:.1%}"
    finally:
        await astop(server)


async def test_stream_whip_names_a_refused_setting(speech_path: Path) -> None:
    server, port = await start_server("--log-level", "warning")
    try:
        code, _, err = await run_cli(
            "stream",
            str(speech_path),
            "--whip",
            f"http://127.0.0.1:{port}/v1/whip",
            "--set",
            "tau1=7",
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        assert code == 2, err
        assert err is not None and b"400 bad_settings" in err and b"tau1" in err, err
        assert b"Traceback" not in err
    finally:
        await astop(server)
