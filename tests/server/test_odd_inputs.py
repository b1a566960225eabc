"""Odd inputs and states, over real sockets: WAV headers, file paths, HEAD,
``/readyz`` while draining; and fuzzing of the WAV reader and the static file path."""

from __future__ import annotations

import asyncio
import io
import json
import struct
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from srvutil import WAIT, ahttp, make_config, open_publisher, speechlike, wav_bytes

from harness import arun
from lipstream.server.app import running
from lipstream.server.http import static_file
from lipstream.wavfile import BadAudio, WavReader


def wav(
    *,
    tag: int = 1,
    channels: int = 1,
    rate: int = 16000,
    bits: int = 16,
    block_align: int | None = None,
    fmt_size: int | None = None,
    data: bytes = b"",
    data_size: int | None = None,
) -> bytes:
    """A WAV file with any header fields (sizes as given, consistent or not)."""
    ba = channels * (bits // 8) if block_align is None else block_align
    fmt = struct.pack("<HHIIHH", tag, channels, rate, rate * ba, ba, bits)
    fmt_chunk = b"fmt " + struct.pack("<I", len(fmt) if fmt_size is None else fmt_size) + fmt
    size = len(data) if data_size is None else data_size
    body = b"WAVE" + fmt_chunk + b"data" + struct.pack("<I", size) + data
    return b"RIFF" + struct.pack("<I", len(body)) + body


GOOD = wav(data=speechlike(seconds=0.3).tobytes())

#: (what, body, words the message must contain)
BAD_WAVS = [
    ("zero channels", wav(channels=0, block_align=2, data=b"\0" * 100), ["channels=0"]),
    ("zero bits", wav(bits=0, block_align=2, data=b"\0" * 100), ["bits_per_sample=0"]),
    ("zero block align", wav(block_align=0, data=b"\0" * 100), ["block_align=0"]),
    ("huge fmt chunk", wav(fmt_size=0xFFFFFFF0, data=b"\0" * 100), ["4294967280"]),
    (
        "truncated data",  # the header says 3.4 s, 1000 bytes are there
        wav(data=b"\0" * 1000, data_size=16000 * 2 * 17 // 5),
        ["108800", "3.4 s", "1000", "16000 Hz"],
    ),
    ("not a WAV", b"hello, this is not audio at all", ["not a WAV file"]),
    ("an MP3", b"ID3\x04\x00\x00\x00\x00\x00\x00" + b"\xff\xfb" * 300, ["not a WAV file"]),
    ("empty RIFF", b"RIFF\x04\x00\x00\x00WAVE", ["no fmt chunk"]),
]


async def test_bad_wav_headers_get_bad_audio_naming_the_values() -> None:
    async with running(make_config()) as app:
        for what, body, words in BAD_WAVS:
            status, text, _ = await ahttp(app, "/v1/analyze", method="POST", body=body)
            err = json.loads(text)["error"]
            assert status == 400 and err["code"] == "bad_audio", (what, status, err)
            for w in words:
                assert w in err["message"], (what, err["message"])
            assert "Traceback" not in err["message"] and "scipy" not in err["message"]
        assert (
            app.registry.get_sample_value("lipstream_protocol_errors_total", {"reason": "internal"})
            is None
        )
        assert (await ahttp(app, "/v1/analyze", method="POST", body=GOOD))[0] == 200


async def test_the_cli_says_the_same(tmp_path: Path) -> None:
    for what, body, words in BAD_WAVS:
        f = tmp_path / "x.wav"
        f.write_bytes(body)
        code, _, raw = await arun(
            sys.executable,
            "-m",
            "lipstream.cli",
            "analyze",
            str(f),
            "-o",
            str(tmp_path / "o"),
            stderr=asyncio.subprocess.PIPE,
        )
        assert raw is not None
        err = raw.decode()
        assert code == 2, (what, err)
        assert err.startswith("lipstream analyze: ") and err.count("\n") == 1, (what, err)
        for w in words:
            assert w in err, (what, err)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=200), st.data())
def test_fuzz_wav_reader_on_arbitrary_bytes(junk: bytes, data: st.DataObject) -> None:
    """Any bytes, split anywhere: samples or BadAudio, nothing else, and the split does
    not matter."""
    body = data.draw(st.sampled_from([junk, GOOD[:44] + junk, GOOD[: len(junk)] + junk]))
    cuts = sorted(data.draw(st.lists(st.integers(0, len(body)), max_size=5)))

    def read(parts: list[bytes]) -> tuple[str, np.ndarray | None]:
        r = WavReader("x")
        try:
            out = [r.push(p) for p in parts]
            r.finish()
        except BadAudio as exc:
            return str(exc), None
        return "", np.concatenate(out) if out else np.zeros(0)

    whole = read([body])
    pieces = read([body[a:b] for a, b in zip([0, *cuts], [*cuts, len(body)], strict=True)])
    assert whole[0] == pieces[0]
    if whole[1] is not None:
        assert pieces[1] is not None and np.array_equal(whole[1], pieces[1])


@settings(max_examples=300, deadline=None)
@given(
    st.sampled_from([1, 3, 0xFFFE, 2, 0]),
    st.integers(0, 70),
    st.integers(0, 400_000),
    st.sampled_from([0, 8, 16, 24, 32, 64, 12]),
    st.integers(0, 200),
    st.integers(0, 0xFFFFFFFF),
    st.integers(0, 0xFFFFFFFF),
)
def test_fuzz_wav_reader_on_header_fields(
    tag: int, channels: int, rate: int, bits: int, ba: int, fmt_size: int, data_size: int
) -> None:
    body = wav(
        tag=tag,
        channels=channels,
        rate=rate,
        bits=bits,
        block_align=ba,
        fmt_size=fmt_size if fmt_size % 7 else None,
        data=b"\x01\x02" * 50,
        data_size=data_size if data_size % 5 else None,
    )
    r = WavReader("x")
    try:
        x = r.push(body)
        r.finish()
    except BadAudio as exc:
        assert str(exc).startswith("x: ")
        return
    assert x.ndim == 1 and np.all(np.isfinite(x))


@settings(
    max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.text(max_size=400))
def test_fuzz_static_path(tmp_path: Path, path: str) -> None:
    (tmp_path / "index.html").write_text("hi")
    got = static_file(tmp_path, "/" + path)
    assert got is None or got[0] == b"hi"


async def test_odd_static_paths_over_a_socket_are_404(tmp_path: Path) -> None:
    (tmp_path / "index.html").write_text("<h1>demo</h1>")
    async with running(make_config(server={"static_dir": str(tmp_path)})) as app:
        for path in ("/" + "a" * 300, "/" + "a" * 300 + "/b", "/%00", "/a/" * 200, "/%ff%fe"):
            status, text, _ = await ahttp(app, path)
            assert status == 404, (path[:20], status, text[:200])
        assert (await ahttp(app, "/"))[0] == 200


async def test_head_sends_headers_only(tmp_path: Path) -> None:
    (tmp_path / "index.html").write_text("<h1>demo</h1>")
    async with running(make_config(server={"static_dir": str(tmp_path)})) as app:
        for path in ("/", "/healthz", "/readyz", "/nothing"):
            r, w = await asyncio.open_connection("127.0.0.1", app.port)
            w.write(f"HEAD {path} HTTP/1.1\r\nHost: x\r\n\r\n".encode())
            raw = await asyncio.wait_for(r.read(), WAIT)
            w.close()
            head, _, body = raw.partition(b"\r\n\r\n")
            assert body == b"", (path, raw)
            length = [h for h in head.split(b"\r\n") if h.lower().startswith(b"content-length")]
            assert length and int(length[0].split(b":")[1]) > 0, head


@pytest.mark.soak
async def test_readyz_answers_503_while_draining() -> None:
    """During the drain the server still answers: ``/readyz`` 503 (as PROTOCOL.md says),
    new WebSockets and analyses 503 ``capacity`` (before, the connection was refused)."""
    async with running(make_config(server={"drain_timeout_s": 5.0})) as app:
        pub = await open_publisher(app)
        await pub.send(speechlike(seconds=1.0).tobytes())
        pub.transport.pause_reading()  # a publisher slow to go: the drain waits for it
        stop = asyncio.create_task(app.shutdown())
        await asyncio.sleep(0)
        status, text, _ = await ahttp(app, "/readyz")
        assert status == 503 and json.loads(text)["state"] == "draining", text
        status, text, _ = await ahttp(app, "/v1/analyze", method="POST", body=GOOD)
        assert status == 503 and json.loads(text)["error"]["code"] == "capacity"
        pub.transport.resume_reading()
        await asyncio.wait_for(stop, WAIT)
        await pub.close()


def test_wav_bytes_helper_is_what_scipy_writes() -> None:
    """The hand-built header above is the standard one (so the cases differ in one field)."""
    x = speechlike(seconds=0.3)
    assert wav(data=x.tobytes()) == wav_bytes(x, 16000)
    assert io.BytesIO(GOOD).read(4) == b"RIFF"


async def test_a_message_flood_is_limited_and_the_neighbour_is_unchanged() -> None:
    """1-sample audio messages as fast as a client can send: the session ends with
    ``rate_limited`` (close 4429) once past its burst; a healthy session beside it gets
    exactly its frames."""
    from srvutil import until_closed, ws_url

    from lipstream import client
    from lipstream.core.analyze import analyze_samples

    cfg = make_config(limits={"max_messages_per_s": 50.0, "message_burst": 100.0})
    async with running(cfg) as app:
        healthy = asyncio.create_task(
            client.stream_samples(ws_url(app), speechlike(seconds=2.0, seed=3), 16000)
        )
        flood = await open_publisher(app)
        sent = 0
        try:
            async with asyncio.timeout(WAIT):
                while sent < 20_000:
                    await flood.send(b"\x01\x00")
                    sent += 1
        except Exception:  # the server closed the connection on us
            pass
        got, code = await until_closed(flood)
        err = json.loads(next(m for m in got if isinstance(m, str) and "error" in m))
        assert err["code"] == "rate_limited" and code == 4429, (err, code)
        assert "max_messages_per_s=50" in err["message"]
        r = await asyncio.wait_for(healthy, WAIT)
        x = speechlike(seconds=2.0, seed=3)
        ref = analyze_samples(x, 16000).to_json()["frames"]
        assert [m.frame_dict() for m in r.frames] == ref


async def test_subscribers_get_ended_when_the_publisher_fails_or_times_out() -> None:
    from srvutil import ws_url
    from websockets.asyncio.client import connect

    cfg = make_config(limits={"idle_timeout_s": 0.5})
    async with running(cfg) as app:
        for how in ("bad message", "idle"):
            sub = await connect(ws_url(app, "/v1/subscribe?room=r&format=json"))
            assert json.loads(await sub.recv())["type"] == "subscribed"
            pub = await connect(ws_url(app, "/v1/publish?room=r"))
            await pub.send(json.dumps({"type": "start", "v": 1, "sample_rate": 16000}))
            assert json.loads(await pub.recv())["type"] == "started"
            await pub.send(speechlike(seconds=0.5).tobytes())
            if how == "bad message":
                await pub.send("{not json")
            got: list[dict[str, object]] = []
            async with asyncio.timeout(WAIT):
                while not got or got[-1]["type"] != "ended":
                    got.append(json.loads(await sub.recv()))
            assert got[-1]["reason"] == "error", (how, got[-1])
            assert got[-1]["frames"] == len([d for d in got if d["type"] == "mouth"])
            await pub.close()
            await sub.close()


def test_client_address_walks_only_trusted_proxies() -> None:
    from lipstream.server.auth import client_address, trusted_networks

    nets = trusted_networks(["10.0.0.0/8", "127.0.0.1"])
    xff = [("X-Forwarded-For", "203.0.113.9, 10.1.2.3")]
    assert client_address("127.0.0.1", xff, nets) == "203.0.113.9"
    assert client_address("127.0.0.1", xff, ()) == "127.0.0.1"  # off: headers ignored
    assert client_address("198.51.100.7", xff, nets) == "198.51.100.7"  # untrusted peer
    # A client's own (forged) entries left of the real one are not believed.
    forged = [("X-Forwarded-For", "1.2.3.4, 203.0.113.9")]
    assert client_address("127.0.0.1", forged, nets) == "203.0.113.9"
    fwd = [("Forwarded", 'for="[2001:db8::17]:4711";proto=https, for=10.0.0.5')]
    assert client_address("127.0.0.1", fwd, nets) == "2001:db8::17"
    assert client_address("127.0.0.1", [("X-Forwarded-For", "junk")], nets) == "127.0.0.1"
    assert client_address("127.0.0.1", [], nets) == "127.0.0.1"


async def test_per_address_limit_behind_a_trusted_proxy() -> None:
    """Behind an ingress every client arrives from the proxy's address: with the proxy
    trusted, the limit counts each forwarded client; without, X-Forwarded-For is ignored."""
    from srvutil import ws_url
    from websockets.asyncio.client import connect

    def via(client_ip: str) -> dict[str, str]:
        return {"X-Forwarded-For": f"{client_ip}, 127.0.0.1"}

    for trusted, second_ok in ((["127.0.0.1"], True), ([], False)):
        cfg = make_config(
            server={"trusted_proxies": trusted}, limits={"max_sessions_per_client": 1}
        )
        async with running(cfg) as app:
            url = ws_url(app, "/v1/subscribe?room=r")
            a = await connect(url, additional_headers=via("203.0.113.1"))
            assert json.loads(await a.recv())["type"] == "subscribed"
            b = await connect(url, additional_headers=via("203.0.113.2"))
            first = json.loads(await b.recv())
            assert (first["type"] == "subscribed") is second_ok, (trusted, first)
            if second_ok:  # the same forwarded client twice is over its limit
                c = await connect(url, additional_headers=via("203.0.113.2"))
                assert json.loads(await c.recv())["code"] == "capacity"
                await c.close()
            else:
                assert first["code"] == "capacity"
            await a.close()
            await b.close()


def test_resampler_is_resample_poly_and_chunk_invariant() -> None:
    from scipy.signal import resample_poly

    from lipstream.wavfile import Resampler, nearest_rate

    assert [nearest_rate(r) for r in (11025, 12000, 96000, 7000, 44100)] == [
        8000,
        16000,
        48000,
        8000,
        44100,
    ]
    rng = np.random.default_rng(1)
    for rate in (11025, 96000, 12345):
        x = 0.3 * rng.standard_normal(2 * rate + 17)
        whole = Resampler(rate, nearest_rate(rate))
        y = np.concatenate([whole.push(x), whole.flush()])
        ref = resample_poly(x, whole.up, whole.down)
        assert y.size == ref.size and np.max(np.abs(y - ref)) < 1e-12
        split = Resampler(rate, nearest_rate(rate))
        cuts = np.cumsum(rng.integers(1, 5000, 400))
        parts = [split.push(p) for p in np.split(x, cuts[cuts < x.size])]
        assert np.array_equal(np.concatenate([*parts, split.flush()]), y)


async def test_files_at_any_rate_are_resampled_cli_and_http_alike(tmp_path: Path) -> None:
    from lipstream.core.analyze import analyze_samples
    from lipstream.wavfile import Resampler

    x = speechlike(sr=11025, seconds=1.5)
    body = wav_bytes(x, 11025)
    f = tmp_path / "a.wav"
    f.write_bytes(body)
    out = tmp_path / "a.json"
    code, _, _ = await arun(
        sys.executable, "-m", "lipstream.cli", "analyze", str(f), "-o", str(out)
    )
    assert code == 0
    async with running(make_config()) as app:
        status, text, _ = await ahttp(app, "/v1/analyze", method="POST", body=body)
    assert status == 200 and text == out.read_bytes()
    doc = json.loads(text)
    r = Resampler(11025, 8000)
    y = np.concatenate([r.push(x / 32768.0), r.flush()])
    assert doc == analyze_samples(y, 8000).to_json()
    assert doc["sample_rate"] == 8000 and abs(doc["duration_s"] - 1.5) < 1e-3


async def test_live_streams_keep_the_protocols_rates() -> None:
    from srvutil import ws_url
    from websockets.asyncio.client import connect

    async with running(make_config()) as app, connect(ws_url(app, "/v1/publish")) as ws:
        await ws.send(json.dumps({"type": "start", "v": 1, "sample_rate": 11025}))
        err = json.loads(await ws.recv())
    assert err["code"] == "bad_settings" and "sample_rate=11025" in err["message"]
