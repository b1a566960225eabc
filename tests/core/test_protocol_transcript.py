"""PROTOCOL.md's whole-session transcript is a session this protocol can have: every line
decodes, and the bookkeeping (states, frame numbers, sample positions, ``ended``) adds up."""

from __future__ import annotations

import math
import re
from pathlib import Path

from lipstream.core.protocol import (
    SAMPLE_WIDTH,
    End,
    Ended,
    Mouth,
    Start,
    Started,
    decode_client,
    decode_server,
)

SPEC = Path(__file__).resolve().parents[2] / "PROTOCOL.md"


def _transcript() -> list[str]:
    text = SPEC.read_text(encoding="utf-8")
    section = text.split("### A whole session", 1)[1]
    block = section.split("```text\n", 1)[1].split("```", 1)[0]
    return block.strip().splitlines()


def test_the_transcript_is_a_whole_valid_session() -> None:
    lines = _transcript()
    start = decode_client(lines[0].removeprefix("C: "))
    assert isinstance(start, Start)
    started = decode_server(lines[1].removeprefix("S: "))
    assert isinstance(started, Started) and started.sample_rate == start.sample_rate
    audio_samples, mouths, ended, closed = 0, [], None, None
    for line in lines[2:]:
        side, body = line.split(": ", 1)
        assert ended is None or side == "S", "nothing is sent after ended"
        if body.startswith("("):
            if side == "C":
                n = int(re.match(r"\((\d+) bytes", body)[1])
                audio_samples += n // SAMPLE_WIDTH[start.encoding]
            else:
                closed = int(re.match(r"\(close (\d+)\)", body)[1])
            continue
        msg = decode_client(body) if side == "C" else decode_server(body)
        if isinstance(msg, Mouth):
            assert msg.session == started.session
            assert set(msg.fields) == set(start.outputs)
            mouths.append(msg)
        elif isinstance(msg, Ended):
            ended = msg
        else:
            assert isinstance(msg, End), msg
    assert ended is not None and closed == 1000
    assert [m.frame for m in mouths] == list(range(len(mouths))) == list(range(ended.frames))
    for m in mouths:
        assert m.sample == math.floor(m.frame * start.sample_rate / start.fps)
        assert m.time == round(m.frame / start.fps, 6)
    assert ended.samples == audio_samples and ended.reason == "end"


def test_no_frame_comes_later_than_the_latency_promised() -> None:
    """A frame is sent after the first audio message that brings ``latency_samples``
    of audio past its instant, not after a later one; ``end`` only flushes frames that
    were not yet due."""
    lines = _transcript()
    start = decode_client(lines[0].removeprefix("C: "))
    started = decode_server(lines[1].removeprefix("S: "))
    assert isinstance(start, Start) and isinstance(started, Started)
    latency = started.latency_samples
    assert latency is not None
    before = received = 0  # samples before the last audio message, and after it
    ending = False
    for line in lines[2:]:
        side, body = line.split(": ", 1)
        if side == "C" and body.startswith("("):
            before, received = (
                received,
                received + int(body[1:].split()[0]) // SAMPLE_WIDTH[start.encoding],
            )
        elif side == "C":
            ending = isinstance(decode_client(body), End)
        elif body.startswith("{"):
            msg = decode_server(body)
            if isinstance(msg, Mouth):
                due = msg.sample + latency
                assert due > (received if ending else before), f"frame {msg.frame} was late"
