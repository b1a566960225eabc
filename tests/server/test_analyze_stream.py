"""``POST /v1/analyze`` streams its response: the bytes of ``lipstream analyze``, piece by
piece, over a real socket; a client that goes away or stops reading costs nothing.

The frames are kept compactly (:class:`lipstream.core.frames.FrameTrack`) and the
response is made a chunk of frames at a time and written as the socket takes it, with
its Content-Length counted first, so the memory of an analysis does not follow the
file's length (bench/RESULTS.md, "Reliability: `/v1/analyze` memory and a soak", shows
it for 1, 10 and 30 minutes).
"""

from __future__ import annotations

import asyncio
import logging
import socket
import struct
import tracemalloc
from pathlib import Path

import pytest
from srvutil import WAIT, ahttp, make_config, run_cli, speechlike, wav_bytes

from harness import deadline
from lipstream.files import JSON_CHUNK
from lipstream.server.app import App, running
from lipstream.server.http import BODY_BLOCK


async def raw_post(
    port: int, path: str, body: bytes, *, rcvbuf: int | None = None
) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    """A POST of ``body`` on a fresh socket (``rcvbuf``: its receive buffer)."""
    sock = socket.socket()
    if rcvbuf is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.setblocking(False)
    await asyncio.get_running_loop().sock_connect(sock, ("127.0.0.1", port))
    r, w = await asyncio.open_connection(sock=sock)
    head = f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Length: {len(body)}\r\n\r\n"
    w.write(head.encode("ascii"))
    view = memoryview(body)
    for i in range(0, len(body), 1 << 16):  # no copy of the body is made here
        w.write(view[i : i + (1 << 16)])
        await w.drain()
    return r, w


async def read_head(
    r: asyncio.StreamReader, wait: float = WAIT
) -> tuple[int, list[tuple[str, str]]]:
    raw = await asyncio.wait_for(r.readuntil(b"\r\n\r\n"), wait)
    lines = raw.decode("latin-1").split("\r\n")[:-2]
    headers = [tuple(h.split(": ", 1)) for h in lines[1:]]
    return int(lines[0].split()[1]), headers  # type: ignore[misc]


def reset(w: asyncio.StreamWriter) -> None:
    """Close with a TCP reset (SO_LINGER 0), as a client that crashes does."""
    sock = w.get_extra_info("socket")
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    w.transport.abort()


async def until(cond: object, what: str) -> None:
    async with asyncio.timeout(WAIT):
        while not cond():  # type: ignore[operator]
            await asyncio.sleep(0.02)


def errors(caplog: pytest.LogCaptureFixture) -> list[str]:
    """Log records at WARNING and above (asyncio's "socket.send() raised" included)."""
    return [f"{r.name}: {r.getMessage()}" for r in caplog.records if r.levelno >= logging.WARNING]


@pytest.mark.parametrize(
    "query",
    ["", "?format=csv&fps=30", "?format=rhubarb-tsv", "?outputs=key,oculus&filter=offline"],
)
async def test_the_streamed_response_is_the_cli_output(
    app: App, tmp_path: Path, query: str
) -> None:
    """A multi-block body (44.1 kHz, so resampled) whose response spans many chunks:
    byte for byte what ``lipstream analyze`` writes, under the head every response has
    (the same headers as ``/healthz``, in the same order) and an exact Content-Length."""
    seconds = 100.0  # 2400 frames: many chunks of JSON_CHUNK; 8.8 MB of body, 135 blocks
    assert seconds * 24 > 4 * JSON_CHUNK
    body = wav_bytes(speechlike(sr=44100, seconds=seconds), 44100)
    assert len(body) > 100 * BODY_BLOCK
    wav = tmp_path / "a.wav"
    wav.write_bytes(body)
    args = [f"--{k}={v}" for k, v in (p.split("=") for p in query.lstrip("?").split("&") if p)]
    code, want, _ = await run_cli("analyze", str(wav), *args, stdout=asyncio.subprocess.PIPE)
    assert code == 0 and want

    r, w = await raw_post(app.port, "/v1/analyze" + query, body)
    try:
        status, headers = await read_head(r)
        got = await asyncio.wait_for(r.read(), WAIT)  # to the end: the server closes
    finally:
        w.close()
    assert status == 200
    names = [k for k, _ in headers]
    ref = await asyncio.to_thread(_healthz_header_names, app.port)
    assert names == ref, (names, ref)
    assert dict(headers)["Content-Length"] == str(len(got))
    assert got == want


def _healthz_header_names(port: int) -> list[str]:
    with socket.create_connection(("127.0.0.1", port), timeout=WAIT) as s:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        raw = b""
        while b"\r\n\r\n" not in raw:
            raw += s.recv(4096)
    lines = raw.split(b"\r\n\r\n")[0].decode().split("\r\n")[1:]
    return [h.split(": ", 1)[0] for h in lines]


async def test_a_client_that_goes_away_mid_response_costs_nothing(
    app: App, caplog: pytest.LogCaptureFixture
) -> None:
    """Clients that reset or close the connection after part of a large response: no
    error logged, the slot freed, the work stopped, and the next request is served."""
    caplog.set_level(logging.WARNING)
    body = wav_bytes(speechlike(seconds=240.0), 16000)  # 4 MiB of JSON
    for close in (reset, lambda w: w.close()):
        r, w = await raw_post(app.port, "/v1/analyze", body, rcvbuf=4096)
        status, headers = await read_head(r)
        assert status == 200 and int(dict(headers)["Content-Length"]) > 3 << 20
        await asyncio.wait_for(r.readexactly(1 << 16), WAIT)
        close(w)
        await until(lambda: app._analyzer.running == 0, "slot freed")
    status, text, _ = await ahttp(
        app, "/v1/analyze", method="POST", body=wav_bytes(speechlike(seconds=1.0), 16000)
    )
    assert status == 200 and text.endswith(b"]}\n")
    assert errors(caplog) == []
    assert app.registry.get_sample_value("lipstream_analyze_requests_total", {"status": "200"}) == 3


async def test_a_client_that_goes_away_during_its_analysis_costs_nothing(
    app: App, caplog: pytest.LogCaptureFixture
) -> None:
    """A client that resets the connection while its analysis runs: no error logged
    (websockets' connection_lost asserted its protocol closed, and failed, before), the
    slot freed, and the server still answers."""
    caplog.set_level(logging.WARNING)
    body = wav_bytes(speechlike(seconds=120.0), 16000)
    _, w = await raw_post(app.port, "/v1/analyze", body)
    await until(lambda: app._analyzer.running == 1, "admitted")
    reset(w)
    await until(lambda: app._analyzer.running == 0, "slot freed")
    assert (await ahttp(app, "/healthz"))[0] == 200
    assert errors(caplog) == []


@pytest.mark.soak
async def test_the_deadline_holds_for_a_client_that_stops_reading(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A client that never reads its (large) response: the connection is aborted at
    ``http_timeout_s`` after it opened, and its slot is held until then (before, the
    slot was freed as soon as the response was handed to websockets, whole)."""
    caplog.set_level(logging.WARNING)
    body = wav_bytes(speechlike(seconds=180.0), 16000)  # at 60 fps: 7 MiB of JSON, more
    timeout = 20.0  # than the socket buffers hold (4 MiB at most on the server's side)
    async with running(make_config(server={"http_timeout_s": timeout})) as app:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        r, w = await raw_post(app.port, "/v1/analyze?fps=60", body, rcvbuf=4096)
        try:
            status, headers = await read_head(r)
            assert status == 200 and int(dict(headers)["Content-Length"]) > 6 << 20
            await until(lambda: app._analyzer.running == 0, "slot freed")
            freed = loop.time() - t0
            assert freed >= timeout - 1.0, f"freed after {freed:.1f} s"
            got = await asyncio.wait_for(r.read(), WAIT)
            assert len(got) < int(dict(headers)["Content-Length"])  # cut at the deadline
        finally:
            w.close()
    assert errors(caplog) == []


#: The server's deadline on a whole request (``http_timeout_s``, 30 s by default) is a
#: wall-clock one: an 8-minute analysis under tracemalloc on a busy machine passed it (the
#: response cut at 3 of 8 MiB, 41 s in, two test processes and a load average of 9 on two
#: cores). The memory tests give it the suite's deadline instead, and wait as long for
#: the answer: its head comes once the whole analysis is done (it has a Content-Length),
#: 26 s into the 8-minute one under tracemalloc at a load average of 6 (WAIT is 20 s).
SLOW_ANALYSIS = {"http_timeout_s": deadline(120.0)}


async def post_and_count(port: int, body: bytes, wait: float = WAIT) -> tuple[int, int, int]:
    """POST ``body``; (status, Content-Length, body bytes received), the body read and
    dropped 64 KiB at a time (so this client holds no copy of it); each of the head and
    the body within ``wait`` seconds."""
    r, w = await raw_post(port, "/v1/analyze", body)
    try:
        status, headers = await read_head(r, wait)
        n = 0
        async with asyncio.timeout(wait):
            while piece := await r.read(1 << 16):
                n += len(piece)
    finally:
        w.close()
    return status, int(dict(headers)["Content-Length"]), n


@pytest.mark.soak
async def test_memory_of_an_analysis_does_not_follow_the_length() -> None:
    """The same analysis (every output, the JSON) of a 1- and an 8-minute upload: the
    8-minute one peaks no higher than the 1-minute one plus its compact frames (34
    bytes each) and some slack, far below its response (about 1 MiB a minute) or its
    body (1.8 MiB a minute). tracemalloc sees the App's allocations (it runs in this
    process, beside a client that keeps nothing)."""
    peaks, sizes = {}, {}
    slow = SLOW_ANALYSIS["http_timeout_s"]
    async with running(make_config(server=SLOW_ANALYSIS)) as app:
        await post_and_count(app.port, wav_bytes(speechlike(seconds=5), 16000))  # warm-up
        for minutes in (1, 8):
            body = wav_bytes(speechlike(seconds=60.0 * minutes), 16000)
            tracemalloc.start()
            try:
                status, length, got = await post_and_count(app.port, body, slow)
                _, peaks[minutes] = tracemalloc.get_traced_memory()
            finally:
                tracemalloc.stop()
            assert status == 200 and got == length
            sizes[minutes] = length
    grow = peaks[8] - peaks[1]
    mib = {m: round(p / 2**20, 2) for m, p in peaks.items()}
    assert sizes[8] - sizes[1] > 6 << 20, sizes  # what a buffered response would add
    assert grow < 7 * 60 * 24 * 34 + (1 << 20), mib
