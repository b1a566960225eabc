"""Streaming a file through the service gives exactly the frames of `lipstream analyze`."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
from srvutil import make_config, run_cli, speechlike, wav_bytes, ws_url

from lipstream import client
from lipstream.core.analyze import analyze_samples
from lipstream.server.app import App, running


@pytest.mark.parametrize("chunk", [1, 160, 1000, 1601, 16000, 10**6])
async def test_stream_equals_analyze_for_any_chunk_size(app: App, chunk: int) -> None:
    seconds = 0.3 if chunk == 1 else 1.5  # one-sample messages: keep the count bounded
    x = speechlike(seconds=seconds)
    if chunk == 1:
        # 4800 messages in well under a second: over the default message rate
        # (limits.max_messages_per_s), which this test is not about.
        cfg = make_config(limits={"max_messages_per_s": 1e6, "message_burst": 1e6})
        async with running(cfg) as fast:
            r = await client.stream_samples(ws_url(fast), x, 16000, chunk_samples=chunk)
    else:
        r = await client.stream_samples(ws_url(app), x, 16000, chunk_samples=chunk)
    assert r.ended is not None and r.ended.samples == x.size
    assert r.analyze_json() == analyze_samples(x, 16000).to_json()


@pytest.mark.parametrize(
    ("sr", "fps", "fmt", "filt", "lookahead", "dtype"),
    [
        (48000, 60, "json", "streaming", 0.0, np.int16),
        (22050, 25, "msgpack", "streaming", 120.0, np.float32),
        (16000, 30, "json", "offline", None, np.int16),
        (8000, 24, "msgpack", "reference", None, np.int16),
    ],
)
async def test_stream_equals_analyze_for_settings(
    app: App, sr: int, fps: int, fmt: str, filt: str, lookahead: float | None, dtype: type
) -> None:
    x = speechlike(sr=sr, seconds=1.2)
    if dtype is np.float32:
        x = (x / 32768.0).astype(np.float32) * np.float32(0.9)
    r = await client.stream_samples(
        ws_url(app),
        x,
        sr,
        fps=fps,
        format=fmt,
        filter=filt,
        lookahead_ms=lookahead,
        chunk_samples=999,
    )
    assert r.start.encoding == ("f32le" if dtype is np.float32 else "s16le")
    ref = analyze_samples(x, sr, fps=fps, filter=filt, lookahead_ms=lookahead).to_json()
    assert r.analyze_json() == ref
    if filt != "streaming":
        assert r.started.latency_ms is None


async def test_started_announces_the_sessions_latency(app: App) -> None:
    from lipstream.core.session import Session, SessionConfig

    r = await client.stream_samples(ws_url(app), speechlike(seconds=0.2), 16000, lookahead_ms=80)
    s = Session(SessionConfig(lookahead_ms=80))
    assert r.started.latency_samples == s.latency_samples
    assert r.started.latency_ms == s.latency_ms


async def test_stream_cli_writes_the_analyze_json_byte_for_byte(app: App, tmp_path: Path) -> None:
    wav = tmp_path / "a.wav"
    wav.write_bytes(wav_bytes(speechlike(seconds=1.0), 16000))
    out_stream, out_analyze = tmp_path / "s.json", tmp_path / "a.json"

    async def run(*args: str) -> int:
        return (await run_cli(*args))[0]

    assert (
        await run(
            "stream", str(wav), "--url", ws_url(app), "--chunk-ms", "37", "-o", str(out_stream)
        )
        == 0
    )
    assert await run("analyze", str(wav), "-o", str(out_analyze)) == 0
    assert out_stream.read_bytes() == out_analyze.read_bytes()


async def test_stream_cli_realtime_and_refusal(app: App, tmp_path: Path) -> None:
    wav = tmp_path / "a.wav"
    wav.write_bytes(wav_bytes(speechlike(seconds=0.3), 16000))
    code, out, _ = await run_cli(
        "stream", str(wav), "--url", ws_url(app), "--realtime", stdout=asyncio.subprocess.PIPE
    )
    assert code == 0 and out is not None and b'"frames":[' in out
    code, _, err = await run_cli(
        "stream", str(wav), "--url", ws_url(app), "--fps", "7", stderr=asyncio.subprocess.PIPE
    )
    assert code == 2 and err is not None and b"bad_settings" in err and b"fps=7" in err
