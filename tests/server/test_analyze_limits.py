"""``POST /v1/analyze`` cannot take a server down, over a real socket.

The body is streamed through the engine in blocks (memory does not follow the file),
admission is counted when the headers arrive (before any body byte), the deadline
really stops the work (and answers 503), and auth covers it as it covers WebSockets.
"""

from __future__ import annotations

import asyncio
import json
import time
import tracemalloc

import jwt
import pytest
from srvutil import WAIT, ahttp, make_config, speechlike, wav_bytes

from harness import deadline
from lipstream.server.app import App, running
from lipstream.server.auth import make_token

SECRET = "s3cret-s3cret-s3cret-s3cret-s3cret"


async def post_partial(
    port: int, body: bytes, upto: int
) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    """POST ``body``'s headers and its first ``upto`` bytes; the rest is the caller's."""
    r, w = await asyncio.open_connection("127.0.0.1", port)
    head = f"POST /v1/analyze HTTP/1.1\r\nHost: x\r\nContent-Length: {len(body)}\r\n\r\n"
    w.write(head.encode("ascii") + body[:upto])
    await w.drain()
    return r, w


async def read_response(r: asyncio.StreamReader) -> tuple[int, dict[str, object]]:
    raw = await asyncio.wait_for(r.read(), WAIT)
    head, _, body = raw.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 "), raw[:200]
    return int(head.split()[1]), json.loads(body) if body else {}


def analyzed_s(app: App) -> float:
    v = app.registry.get_sample_value("lipstream_audio_seconds_total", {"source": "analyze"})
    return v or 0.0


async def until(cond: object, what: str) -> None:
    async with asyncio.timeout(WAIT):
        while not cond():  # type: ignore[operator]
            await asyncio.sleep(0.02)


async def test_admission_is_counted_before_the_body_is_read() -> None:
    """A client that sends headers and holds back its body occupies a slot (and so the
    limit bounds bodies in flight); the next request is refused at once with 503."""
    body = wav_bytes(speechlike(seconds=2.0), 16000)
    async with running(make_config(limits={"max_analyze_concurrent": 1})) as app:
        r, w = await post_partial(app.port, body, len(body) - 1)  # all but the last byte
        await until(lambda: app._analyzer.running == 1, "first admitted")
        status, text, _ = await ahttp(app, "/v1/analyze", method="POST", body=body)
        err = json.loads(text)["error"]
        assert status == 503 and err["code"] == "capacity", err
        assert "max_analyze_concurrent=1" in err["message"]
        # The held-back request completes normally once its last byte arrives.
        w.write(body[-1:])
        await w.drain()
        status_1, _ = await asyncio.wait_for(_status_only(r), WAIT)
        w.close()
        assert status_1 == 200
        assert app._analyzer.running == 0
        status, _, _ = await ahttp(app, "/v1/analyze", method="POST", body=body)
        assert status == 200


async def _status_only(r: asyncio.StreamReader) -> tuple[int, bytes]:
    raw = await r.read()
    return int(raw.split()[1]), raw


@pytest.mark.soak
async def test_memory_of_an_analysis_does_not_follow_the_body() -> None:
    """An 8-minute upload is analysed block by block: the server never holds the body
    (15 MiB), let alone its samples as floats (61 MiB). tracemalloc sees numpy's and
    Python's allocations of this process (the App runs in it)."""
    minutes = 8
    body = wav_bytes(speechlike(seconds=60.0 * minutes), 16000)
    # test_analyze_stream.SLOW_ANALYSIS: the request's deadline, scaled as the suite's,
    # and as long a wait for the answer (its head comes once the analysis is done).
    slow = deadline(120.0)
    async with running(make_config(server={"http_timeout_s": slow})) as app:
        # Warm up (engine kernels, first-call caches) outside the measured window.
        await ahttp(app, "/v1/analyze", method="POST", body=body[: 1 << 16])
        tracemalloc.start()
        try:
            status, text, _ = await ahttp(
                app, "/v1/analyze?outputs=key,lip_height", method="POST", body=body, timeout=slow
            )
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
    assert status == 200
    assert len(json.loads(text)["frames"]) == minutes * 60 * 24
    # Before: the body, its float64 samples (4x the body) and every analysis window
    # (25x) at once. Now: one block's windows, the compact frames and one chunk of the
    # response (tests/server/test_analyze_stream.py shows the peak flat in the length);
    # the whole response is in this process too, as the test's client reads it.
    assert peak < len(body), f"peak {peak / 2**20:.1f} MiB for a {len(body) / 2**20:.1f} MiB body"


async def test_the_deadline_stops_a_stalled_upload_with_503() -> None:
    """A body that stops arriving gets 503 ``timeout`` before ``http_timeout_s`` (the
    connection was aborted with no response before), and its slot is freed."""
    body = wav_bytes(speechlike(seconds=4.0), 16000)
    async with running(make_config(server={"http_timeout_s": 2.0})) as app:
        r, w = await post_partial(app.port, body, len(body) // 2)
        status, doc = await read_response(r)
        w.close()
        assert status == 503, doc
        err = doc["error"]
        assert isinstance(err, dict) and err["code"] == "timeout"
        assert "http_timeout_s=2" in err["message"], err
        await until(lambda: app._analyzer.running == 0, "slot freed")
        assert (
            app.registry.get_sample_value("lipstream_analyze_requests_total", {"status": "503"})
            == 1
        )


async def test_the_deadline_stops_the_work_and_the_limit_holds() -> None:
    """Long files whose analysis outlives the deadline: each client gets 503, no more
    than ``max_analyze_concurrent`` analyses ever run, and once the answers are out the
    analysis stops (no audio is analysed any more)."""
    body = wav_bytes(speechlike(seconds=600.0), 16000)  # far more than 1.5 s of work
    cfg = make_config(server={"http_timeout_s": 1.5}, limits={"max_analyze_concurrent": 2})
    async with running(cfg) as app:
        peak = 0

        async def watch() -> None:
            nonlocal peak
            while True:
                peak = max(peak, app._analyzer.running)
                await asyncio.sleep(0.005)

        watcher = asyncio.create_task(watch())
        try:
            results = []
            for _ in range(2):  # two waves, as the reproduction
                results += await asyncio.gather(
                    *(ahttp(app, "/v1/analyze", method="POST", body=body) for _ in range(3))
                )
        finally:
            watcher.cancel()
        codes = sorted(json.loads(t)["error"]["code"] for s, t, _ in results)
        assert all(s == 503 for s, _, _ in results), [s for s, _, _ in results]
        assert set(codes) <= {"timeout", "capacity"} and "timeout" in codes
        assert peak <= 2
        await until(lambda: app._analyzer.running == 0, "work stopped")
        done = analyzed_s(app)
        assert done < 6 * 600.0
        await asyncio.sleep(0.5)  # a window for a runaway thread to show itself
        assert analyzed_s(app) == done


async def test_analyze_has_the_websockets_auth_and_metrics_can_be_protected() -> None:
    body = wav_bytes(speechlike(seconds=0.3), 16000)
    metrics_token = "m" * 24
    cfg = make_config(
        auth={"secret": SECRET, "origins": ["https://ok.example"], "metrics_token": metrics_token}
    )

    def tok(role: str, **claims: object) -> str:
        return jwt.encode(
            {"room": "r", "role": role, "exp": int(time.time()) + 60, **claims}, SECRET, "HS256"
        )

    async with running(cfg) as app:

        async def post(path: str = "/v1/analyze", **headers: str) -> tuple[int, str]:
            status, text, _ = await ahttp(app, path, method="POST", body=body, headers=headers)
            return status, json.loads(text)["error"]["code"] if status != 200 else ""

        assert await post() == (401, "unauthorized")
        assert await post(Authorization="Bearer nonsense") == (401, "unauthorized")
        assert await post(Authorization=f"Bearer {tok('subscribe')}") == (403, "forbidden")
        assert await post(
            Authorization=f"Bearer {tok('analyze')}", Origin="https://evil.example"
        ) == (403, "forbidden")
        assert await post(Authorization=f"Bearer {tok('analyze')}") == (200, "")
        assert await post(f"/v1/analyze?token={tok('publish')}", Origin="https://ok.example") == (
            200,
            "",
        )
        # JWT times must be numbers (PyJWT takes digit strings).
        as_string = jwt.encode(
            {"role": "analyze", "exp": str(int(time.time()) + 60)}, SECRET, "HS256"
        )
        assert await post(Authorization=f"Bearer {as_string}") == (401, "unauthorized")
        # /metrics wants its own static token.
        assert (await ahttp(app, "/metrics"))[0] == 401
        bad = {"Authorization": "Bearer " + "x" * 24}
        assert (await ahttp(app, "/metrics", headers=bad))[0] == 403
        ok = {"Authorization": f"Bearer {metrics_token}"}
        status, text, _ = await ahttp(app, "/metrics", headers=ok)
        assert status == 200 and b"lipstream_analyze_requests_total" in text
        # A publish token made by the library still works on WebSockets (unchanged).
        assert make_token(SECRET, "r", "publish")


@pytest.mark.parametrize("claim", ["exp", "nbf", "iat"])
async def test_websocket_tokens_need_numeric_times(claim: str) -> None:
    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidStatus

    claims: dict[str, object] = {"room": "r", "role": "subscribe", "exp": int(time.time()) + 60}
    claims[claim] = str(int(time.time()) + (60 if claim == "exp" else -60))
    token = jwt.encode(claims, SECRET, "HS256")
    async with running(make_config(auth={"secret": SECRET})) as app:
        with pytest.raises(InvalidStatus) as e:
            async with connect(f"ws://127.0.0.1:{app.port}/v1/subscribe?room=r&token={token}"):
                pass
        assert e.value.response.status_code == 401
        assert b"must be a number" in e.value.response.body
