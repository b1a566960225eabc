"""PROTOCOL.md's WHIP transcript is a session this server has: the data channel's lines
decode and add up, and the request it shows gets the answer it shows from a real server
(a real aiortc offer, the transcript's query; the same status, headers, answer shape,
``started`` settings and frames)."""

from __future__ import annotations

import math
import re
from pathlib import Path

from srvutil import ahttp

from lipstream.core.protocol import Ended, Mouth, Started, decode_server
from lipstream.server.app import App
from lipstream.wavfile import read_wav
from lipstream.whip_client import publish
from opusutil import to_48k

SPEC = Path(__file__).resolve().parents[2] / "PROTOCOL.md"


def transcript() -> list[tuple[str, str]]:
    text = SPEC.read_text(encoding="utf-8")
    block = text.split("### A WHIP session", 1)[1].split("```text\n", 1)[1].split("```", 1)[0]
    out = []
    for line in block.strip().splitlines():
        side, _, body = line.partition(": ")
        out.append((side, body))
    return out


def test_the_data_channel_lines_are_a_whole_session() -> None:
    lines = transcript()
    post = lines[0][1]
    assert post.startswith("POST /v1/whip?") and post.endswith(" HTTP/1.1")
    assert ("S", "HTTP/1.1 201 Created") in lines
    location = next(b for s, b in lines if b.startswith("Location: ")).split(": ", 1)[1]
    assert re.fullmatch(r"/v1/whip/[0-9a-f]{32}", location)
    assert ("C", f"DELETE {location} HTTP/1.1") in lines
    assert lines[-1] == ("S", "HTTP/1.1 200 OK")
    msgs = [decode_server(b) for s, b in lines if s == "D"]
    started, ended = msgs[0], msgs[-1]
    assert isinstance(started, Started) and isinstance(ended, Ended)
    etag = next(b for s, b in lines if b.startswith("ETag: ")).split(": ", 1)[1]
    assert etag == f'"{started.session}"'
    mouths = [m for m in msgs if isinstance(m, Mouth)]
    assert len(mouths) == len(msgs) - 2 == ended.frames
    assert [m.frame for m in mouths] == list(range(ended.frames))
    for m in mouths:
        assert m.session == started.session and set(m.fields) == set(started.outputs)
        assert m.sample == math.floor(m.frame * started.sample_rate / started.fps)
    assert ended.reason == "end" and ended.samples >= mouths[-1].sample
    # The answer offers the server's loopback host candidate only.
    answer = [b for s, b in lines if s == "S" and b.startswith("a=candidate")]
    assert answer and all(" 127.0.0.1 " in c and c.endswith("typ host") for c in answer)


async def test_a_real_server_answers_as_the_transcript_shows(app: App, tmp_path: Path) -> None:
    lines = transcript()
    query = lines[0][1].split(" ")[1].split("?", 1)[1]
    settings = dict(kv.split("=", 1) for kv in query.split("&"))
    shown = [decode_server(b) for s, b in lines if s == "D"]
    shown_started = shown[0]
    assert isinstance(shown_started, Started)
    bob = tmp_path / "bob.wav"
    import subprocess

    subprocess.run(["espeak-ng", "-w", str(bob), "Bob"], check=True, timeout=60)
    x, sr = read_wav(bob)
    got = await publish(f"http://127.0.0.1:{app.port}/v1/whip", to_48k(x, sr), settings=settings)
    assert got.started is not None and got.ended is not None and got.location is not None
    real = got.started.to_dict()
    for k, v in shown_started.to_dict().items():
        if k != "session":
            assert real[k] == v, (k, real[k], v)
    assert re.fullmatch(rf"http://127\.0\.0\.1:{app.port}/v1/whip/[0-9a-f]{{32}}", got.location)
    # The frames of the word: the same values. (After it, the client's 100 ms of
    # silence may end a packet sooner or later: whip_client's DELETE.)
    word = x.size * 48000 // sr
    shown_frames = [m.frame_dict() for m in shown if isinstance(m, Mouth) and m.sample < word]
    assert [m.frame_dict() for m in got.frames][: len(shown_frames)] == shown_frames
    shown_ended = shown[-1]
    assert isinstance(shown_ended, Ended)
    assert got.ended.reason == "end" and abs(got.ended.samples - shown_ended.samples) <= 2 * 960
    # And the resource is gone after the DELETE.
    status, _, _ = await ahttp(app, got.location.split(str(app.port), 1)[1], method="DELETE")
    assert status == 404
