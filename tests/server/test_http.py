"""Plain HTTP on the service port: health, readiness, metrics, /v1/analyze, static files."""

from __future__ import annotations

import asyncio
import json
import os
from pathlib import Path

from srvutil import WAIT, ahttp, make_config, run_cli, speechlike, wav_bytes, ws_url

from lipstream import client
from lipstream.core.analyze import analyze_samples
from lipstream.server.app import App, running


async def test_health_ready_metrics(app: App) -> None:
    assert (await ahttp(app, "/healthz"))[:2] == (200, b"ok\n")
    status, body, _ = await ahttp(app, "/readyz")
    assert status == 200 and json.loads(body) == {
        "ready": True,
        "state": "serving",
        "broker": "ok",
        "worker": 0,  # one process: worker 0
        "pid": os.getpid(),  # the App runs in this test's process
    }
    await client.stream_samples(ws_url(app), speechlike(seconds=0.5), 16000)
    status, body, headers = await ahttp(app, "/metrics")
    assert status == 200 and headers["Content-Type"].startswith("text/plain")
    text = body.decode()
    for name in (
        "lipstream_sessions_active",
        "lipstream_subscribers_active",
        "lipstream_audio_seconds_total",
        "lipstream_frames_sent_total",
        "lipstream_chunk_processing_seconds_bucket",
        "lipstream_dropped_frames_total",
    ):
        assert name in text
    assert app.registry.get_sample_value("lipstream_audio_seconds_total", {"source": "live"}) == 0.5
    assert app.registry.get_sample_value("lipstream_frames_sent_total", {"role": "publish"}) == 12


async def test_analyze_endpoint_returns_the_analyze_json(app: App) -> None:
    x = speechlike(seconds=1.0)
    status, body, headers = await ahttp(
        app,
        "/v1/analyze?fps=30&lookahead_ms=60&gender=female",
        method="POST",
        body=wav_bytes(x, 16000),
    )
    assert status == 200 and headers["Content-Type"] == "application/json"
    ref = analyze_samples(x / 32768.0, 16000, fps=30, lookahead_ms=60, gender="female").to_json()
    assert json.loads(body) == ref


async def test_analyze_matches_the_cli_byte_for_byte(app: App, tmp_path: Path) -> None:
    wav = tmp_path / "a.wav"
    wav.write_bytes(wav_bytes(speechlike(seconds=0.7), 16000))
    out = tmp_path / "a.json"
    assert (await run_cli("analyze", str(wav), "-o", str(out)))[0] == 0
    status, body, _ = await ahttp(app, "/v1/analyze", method="POST", body=wav.read_bytes())
    assert status == 200 and body == out.read_bytes()


async def test_analyze_refusals_name_the_bad_value(app: App) -> None:
    good = wav_bytes(speechlike(seconds=0.2), 16000)
    cases = [
        ("/v1/analyze?format=moho9", good, 400, "format='moho9'"),
        ("/v1/analyze?fps=7", good, 400, "fps=7"),
        ("/v1/analyze?fps=abc", good, 400, "fps='abc'"),
        ("/v1/analyze?colour=red", good, 400, "colour"),
        ("/v1/analyze?filter=magic", good, 400, "filter='magic'"),
        ("/v1/analyze", b"RIFF not really a wav", 400, "not a WAV file"),
        (
            "/v1/analyze",
            wav_bytes(speechlike(sr=1000, seconds=0.1), 500),
            400,
            "sample_rate=500",
        ),
    ]
    for path, body, want, needle in cases:
        status, text, _ = await ahttp(app, path, method="POST", body=body)
        err = json.loads(text)["error"]
        assert status == want and needle in err["message"], (path, status, err)
        assert "Traceback" not in err["message"]
    status, _, _ = await ahttp(app, "/v1/analyze")
    assert status == 405
    assert app.registry.get_sample_value(
        "lipstream_analyze_requests_total", {"status": "400"}
    ) == len(cases)


async def test_analyze_body_limit() -> None:
    async with running(make_config(limits={"max_analyze_bytes": 1000})) as app:
        # Headers only: the server answers 413 without reading the body (a client that
        # already pushed the whole body may see a reset instead, as with any server).
        r, w = await asyncio.open_connection("127.0.0.1", app.port)
        w.write(b"POST /v1/analyze HTTP/1.1\r\nHost: x\r\nContent-Length: 5000\r\n\r\n")
        head = await asyncio.wait_for(r.read(), WAIT)
        w.close()
        assert head.startswith(b"HTTP/1.1 413") and b'"too_big"' in head
        assert (await ahttp(app, "/healthz"))[0] == 200


async def test_unknown_paths_and_static_files(tmp_path: Path) -> None:
    (tmp_path / "index.html").write_text("<h1>demo</h1>")
    (tmp_path / "js").mkdir()
    (tmp_path / "js" / "app.js").write_text("1;")
    (tmp_path.parent / "secret.txt").write_text("no")
    async with running(make_config(server={"static_dir": str(tmp_path)})) as app:
        status, body, headers = await ahttp(app, "/")
        assert (
            status == 200
            and body == b"<h1>demo</h1>"
            and headers["Content-Type"].startswith("text/html")
        )
        status, _, headers = await ahttp(app, "/js/app.js")
        assert status == 200 and "javascript" in headers["Content-Type"]
        assert (await ahttp(app, "/../secret.txt"))[0] == 404
        assert (await ahttp(app, "/%2e%2e/secret.txt"))[0] == 404
        assert (await ahttp(app, "/nothing"))[0] == 404
        assert (await ahttp(app, "/healthz", method="DELETE"))[0] == 405


async def test_healthcheck_command(app: App) -> None:
    async def run(url: str) -> int:
        return (await run_cli("healthcheck", "--url", url, stderr=asyncio.subprocess.DEVNULL))[0]

    assert await run(f"http://127.0.0.1:{app.port}/healthz") == 0
    assert await run(f"http://127.0.0.1:{app.port}/nothing") == 1
    assert await run("http://127.0.0.1:9/healthz") == 1


async def test_chunked_body_gets_411_not_silence(app: App) -> None:
    """A body in a transfer coding is refused with a reason, not dropped silently."""
    r, w = await asyncio.open_connection("127.0.0.1", app.port)
    w.write(
        b"POST /v1/analyze HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n"
        b"4\r\nRIFF\r\n0\r\n\r\n"
    )
    await w.drain()
    raw = await asyncio.wait_for(r.read(), WAIT)
    w.close()
    head, _, body = raw.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 411")
    err = json.loads(body)["error"]
    assert err["code"] == "length_required" and "Content-Length" in err["message"]
    status, _, _ = await ahttp(app, "/healthz")  # the server carries on
    assert status == 200
