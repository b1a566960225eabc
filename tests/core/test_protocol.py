"""The wire protocol: golden examples, codecs, a fuzzed decoder, the publisher state machine."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from lipstream.core.analyze import analyze_samples
from lipstream.core.protocol import (
    MAX_TUNING_KEYS,
    OUTPUTS,
    TUNING_FIELDS,
    Audio,
    End,
    Ended,
    Error,
    ErrorCode,
    InvalidState,
    Limits,
    Mouth,
    Mouths,
    ProtocolError,
    PublishProtocol,
    Start,
    Started,
    State,
    decode_client,
    decode_server,
    encode,
    encode_json,
    encode_msgpack,
    parse_tuning_value,
)

EXAMPLES = Path(__file__).resolve().parents[2] / "protocol" / "examples"


def speechlike(sr: int = 16000, seconds: float = 1.0) -> np.ndarray:
    t = np.arange(int(sr * seconds)) / sr
    gate = (np.sin(2 * np.pi * 2.5 * t) > 0).astype(np.float64)
    x = 0.4 * gate * (np.sin(2 * np.pi * 180 * t) + 0.5 * np.sin(2 * np.pi * 700 * t))
    return (x * 20000).astype(np.int16)


# --- golden examples ---------------------------------------------------------------------


def test_there_are_examples_of_every_message() -> None:
    names = {p.stem for p in EXAMPLES.glob("*.json")}
    for t in ("start", "end"):
        assert f"c2s-{t}" in names
    for t in ("started", "mouth", "mouths", "dropped", "ended", "error", "subscribed"):
        assert f"s2c-{t}" in names


@pytest.mark.parametrize("path", sorted(EXAMPLES.glob("c2s-*.json")), ids=lambda p: p.stem)
def test_client_examples_decode(path: Path) -> None:
    text = path.read_text()
    msg = decode_client(text)
    assert isinstance(msg, Start | End)
    # Re-encoding gives an object that decodes to the same message.
    assert decode_client(encode_json(msg)) == msg


@pytest.mark.parametrize("path", sorted(EXAMPLES.glob("s2c-*.json")), ids=lambda p: p.stem)
def test_server_examples_decode_in_both_formats(path: Path) -> None:
    text = path.read_text()
    msg = decode_server(text)
    assert msg.to_dict() == json.loads(text)  # nothing lost, nothing invented
    assert decode_server(encode_msgpack(msg)) == msg
    assert decode_server(encode_json(msg)) == msg


# --- codecs ------------------------------------------------------------------------------


def test_mouth_is_msgpack_by_default_control_is_always_json() -> None:
    m = Mouth("s", 3, 2000, 0.125, {"key": 1, "lip_height": 0.5})
    assert isinstance(encode(m, "msgpack"), bytes)
    assert isinstance(encode(m, "json"), str)
    e = Ended("s", 1, 2, "end")
    assert isinstance(encode(e, "msgpack"), str)
    assert msgpack.unpackb(encode(m, "msgpack")) == json.loads(encode(m, "json"))


def test_mouth_frame_dict_is_the_analyze_frame() -> None:
    res = analyze_samples(speechlike(), 16000)
    for f in res.frames[:10]:
        m = Mouth.from_frame("s", f, OUTPUTS)
        assert m.frame_dict() == f.to_dict()
        only = Mouth.from_frame("s", f, ("key", "lip_height"))
        assert set(only.frame_dict()) == {"frame", "time", "sample", "key", "lip_height"}
        assert decode_server(encode_msgpack(m)) == m


def test_outputs_filter_fields() -> None:
    res = analyze_samples(speechlike(), 16000)
    m = Mouth.from_frame("s", res.frames[0], ("key",))
    assert set(m.to_dict()) == {"type", "session", "frame", "sample", "time", "key"}


@pytest.mark.parametrize(
    ("data", "code", "needle"),
    [
        ("{", ErrorCode.MALFORMED, "not valid JSON"),
        ("[1,2]", ErrorCode.MALFORMED, "JSON object"),
        ('{"type": 5}', ErrorCode.MALFORMED, "type=5"),
        ('{"type": "hello"}', ErrorCode.UNKNOWN_TYPE, "'hello'"),
        ('{"type": "start", "sample_rate": 16000}', ErrorCode.MALFORMED, "'v'"),
        ('{"type": "start", "v": 2, "sample_rate": 16000}', ErrorCode.UNSUPPORTED_VERSION, "v=2"),
        ('{"type": "start", "v": 1, "sample_rate": "x"}', ErrorCode.MALFORMED, "sample_rate='x'"),
        (
            '{"type": "start", "v": 1, "sample_rate": 16000, "lookahead_ms": NaN}',
            ErrorCode.MALFORMED,
            "NaN",
        ),
        (
            '{"type": "start", "v": 1, "sample_rate": 16000, "lookahead_ms": 1e999}',
            ErrorCode.MALFORMED,
            "lookahead_ms",
        ),
        (
            '{"type": "start", "v": 1, "sample_rate": 16000, "encoding": "mp3"}',
            ErrorCode.BAD_SETTINGS,
            "'mp3'",
        ),
        (
            '{"type": "start", "v": 1, "sample_rate": 16000, "format": "xml"}',
            ErrorCode.BAD_SETTINGS,
            "'xml'",
        ),
        (
            '{"type": "start", "v": 1, "sample_rate": 16000, "outputs": ["nose"]}',
            ErrorCode.BAD_SETTINGS,
            "'nose'",
        ),
        (
            '{"type": "start", "v": 1, "sample_rate": 16000, "sample_rte": 1}',
            ErrorCode.MALFORMED,
            "sample_rte",
        ),
        ('{"type": "end", "x": 1}', ErrorCode.MALFORMED, "'x'"),
        ("x" * 5000, ErrorCode.TOO_BIG, "max_control_bytes"),
        (b"\0" * (2 << 20), ErrorCode.TOO_BIG, "max_audio_bytes"),
    ],
)
def test_decoder_errors_name_the_bad_value(data: str | bytes, code: ErrorCode, needle: str) -> None:
    with pytest.raises(ProtocolError) as ei:
        decode_client(data)
    assert ei.value.code is code
    assert needle in ei.value.message


def test_error_messages_do_not_echo_megabytes() -> None:
    with pytest.raises(ProtocolError) as ei:
        decode_client(json.dumps({"type": "z" * 3000}))
    assert len(ei.value.message) < 200


# --- fuzzing -------------------------------------------------------------------------------

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda kids: (
        st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=10), kids, max_size=4)
    ),
    max_leaves=12,
)
start_fields = st.fixed_dictionaries(
    {"type": st.just("start")},
    optional={
        "v": st.one_of(st.just(1), json_values),
        "sample_rate": st.one_of(st.sampled_from([8000, 16000, 11025, 0, -1]), json_values),
        "encoding": st.one_of(st.sampled_from(["s16le", "f32le", "x"]), json_values),
        "fps": st.one_of(st.sampled_from([24, 60, 7]), json_values),
        "lookahead_ms": st.one_of(st.none(), st.floats(), json_values),
        "gender": json_values,
        "outputs": st.one_of(st.lists(st.sampled_from(["key", "lip_height", "zzz"])), json_values),
        "format": st.one_of(st.sampled_from(["json", "msgpack"]), json_values),
    },
)


def _total(fn: Any, data: Any) -> None:
    try:
        fn(data)
    except ProtocolError as exc:
        assert exc.message and isinstance(exc.code, ErrorCode)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(st.binary(max_size=64), st.text(max_size=64)))
def test_decode_client_is_total_on_garbage(data: bytes | str) -> None:
    _total(decode_client, data)


@settings(max_examples=300, deadline=None)
@given(st.one_of(json_values, start_fields))
def test_decode_client_is_total_on_json(obj: Any) -> None:
    _total(decode_client, json.dumps(obj))


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(max_size=64), st.text(max_size=64), json_values.map(json.dumps)))
def test_decode_server_is_total(data: bytes | str) -> None:
    _total(decode_server, data)


@settings(max_examples=200, deadline=None)
@given(json_values)
def test_decode_server_is_total_on_msgpack(obj: Any) -> None:
    try:
        data = msgpack.packb(obj)
    except OverflowError:  # ints beyond 64 bits cannot be msgpack at all
        assume(False)
    _total(decode_server, data)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(
        st.one_of(st.binary(max_size=40), st.text(max_size=40), start_fields.map(json.dumps)),
        max_size=6,
    )
)
def test_publish_protocol_never_raises_on_client_input(messages: list[bytes | str]) -> None:
    p = PublishProtocol("s")
    for m in messages:
        if p.state in (State.ENDED, State.FAILED):
            break
        out = p.receive(m)
        if p.state is State.FAILED:
            assert isinstance(out[-1], Error)


# --- the publisher state machine -------------------------------------------------------------

START = json.dumps({"type": "start", "v": 1, "sample_rate": 16000})


def test_publish_happy_path_matches_analyze() -> None:
    x = speechlike()
    p = PublishProtocol("abc", room="r")
    started = p.receive(START)
    assert isinstance(started[0], Started) and started[0].latency_samples and started[0].room == "r"
    out = []
    pcm = x.astype("<i2").tobytes()
    for off in range(0, len(pcm), 1234):  # even chunk sizes: whole samples
        out += p.receive(pcm[off : off + 1234])
    out += p.receive('{"type":"end"}')
    assert p.state is State.ENDED
    assert isinstance(out[-1], Ended) and out[-1].samples == len(x)
    frames = [m.frame_dict() for m in out if isinstance(m, Mouth)]
    assert frames == analyze_samples(x, 16000).to_json()["frames"]
    assert out[-1].frames == len(frames)


@pytest.mark.parametrize(
    ("first", "then", "code"),
    [
        (None, b"\0\0", ErrorCode.BAD_STATE),
        (None, '{"type":"end"}', ErrorCode.BAD_STATE),
        (START, START, ErrorCode.BAD_STATE),
        (START, b"\0\0\0", ErrorCode.BAD_AUDIO),
        (
            json.dumps({"type": "start", "v": 1, "sample_rate": 16000, "encoding": "f32le"}),
            b"\0" * 6,
            ErrorCode.BAD_AUDIO,
        ),
        (
            json.dumps({"type": "start", "v": 1, "sample_rate": 16000, "encoding": "f32le"}),
            np.array([0.1, math.nan], "<f4").tobytes(),
            ErrorCode.BAD_AUDIO,
        ),
        (None, json.dumps({"type": "start", "v": 1, "sample_rate": 11025}), ErrorCode.BAD_SETTINGS),
        (
            None,
            json.dumps({"type": "start", "v": 1, "sample_rate": 16000, "fps": 7}),
            ErrorCode.BAD_SETTINGS,
        ),
    ],
)
def test_publish_errors_are_sticky_states(
    first: str | None, then: str | bytes, code: ErrorCode
) -> None:
    p = PublishProtocol("s")
    if first is not None:
        p.receive(first)
    out = p.receive(then)
    assert isinstance(out[-1], Error) and out[-1].code is code
    assert p.state is State.FAILED
    with pytest.raises(InvalidState):
        p.receive(START)


def test_session_length_limit() -> None:
    p = PublishProtocol("s", Limits(max_session_s=0.1))
    p.receive(START)
    assert p.receive(b"\0\0" * 1000) is not None and p.state is State.STREAMING
    out = p.receive(b"\0\0" * 1000)
    assert isinstance(out[-1], Error) and out[-1].code is ErrorCode.SESSION_TOO_LONG


def test_finish_flushes_and_finish_before_start_is_silent() -> None:
    p = PublishProtocol("s")
    assert p.finish() == [] and p.state is State.ENDED
    p = PublishProtocol("s")
    p.receive(START)
    p.receive(speechlike().tobytes())
    out = p.finish()
    assert isinstance(out[-1], Ended) and out[-1].reason == "end"
    assert any(isinstance(m, Mouth) for m in out)


def test_audio_message_is_audio() -> None:
    assert decode_client(b"\1\2") == Audio(b"\1\2")


# --- tuning and worker (additive fields of v1) ---------------------------------------------


def test_start_without_tuning_is_the_old_message() -> None:
    start = decode_client(EXAMPLES.joinpath("c2s-start.json").read_text())
    assert isinstance(start, Start) and start.tuning == {}
    assert "tuning" not in start.to_dict()  # old servers refuse unknown fields


def test_start_tuning_reaches_the_session_and_is_echoed() -> None:
    text = EXAMPLES.joinpath("c2s-start-tuning.json").read_text()
    p = PublishProtocol("s", worker=3)
    (started,) = p.receive(text)
    assert isinstance(started, Started) and started.worker == 3
    assert started.tuning is not None and set(started.tuning) == set(TUNING_FIELDS)
    sent = json.loads(text)["tuning"]
    assert {k: started.tuning[k] for k in sent} == sent
    res = analyze_samples(speechlike(), 16000, **sent)
    frames = p.receive(speechlike().tobytes()) + p.finish()
    assert [m.frame_dict() for m in frames if isinstance(m, Mouth)] == [
        f.to_dict() for f in res.frames
    ]


@pytest.mark.parametrize(
    ("tuning", "code", "needle"),
    [
        ("[1]", ErrorCode.MALFORMED, "tuning=[1]"),
        ('{"tau9": 1}', ErrorCode.BAD_SETTINGS, "'tau9'"),
        ('{"sample_rate": 8000}', ErrorCode.BAD_SETTINGS, "'sample_rate'"),
        ('{"alpha": null}', ErrorCode.BAD_SETTINGS, "alpha=None"),
        ('{"alpha": {"x": 1}}', ErrorCode.BAD_SETTINGS, "alpha={'x': 1}"),
        ('{"alpha": 1.5}', ErrorCode.BAD_SETTINGS, "alpha=1.5"),
        ('{"valley_keys": 1}', ErrorCode.BAD_SETTINGS, "valley_keys=1"),
        (
            json.dumps({f"k{i}": 1 for i in range(MAX_TUNING_KEYS + 1)}),
            ErrorCode.BAD_SETTINGS,
            "at most",
        ),
    ],
)
def test_bad_tuning_is_refused_naming_it(tuning: str, code: ErrorCode, needle: str) -> None:
    (err,) = PublishProtocol("s").receive(
        '{"type":"start","v":1,"sample_rate":16000,"tuning":' + tuning + "}"
    )
    assert isinstance(err, Error) and err.code is code and needle in err.message, err


def test_tuning_values_from_text() -> None:
    assert [parse_tuning_value(t) for t in ("0.03", "9", "true", "false", "eq5", "NaN", "[1]")] == [
        0.03,
        9,
        True,
        False,
        "eq5",
        "NaN",
        "[1]",
    ]


def test_clients_ignore_unknown_tuning_names_and_missing_fields() -> None:
    d = json.loads(EXAMPLES.joinpath("s2c-started.json").read_text())
    d["tuning"]["a_future_setting"] = 2
    m = decode_server(json.dumps(d))
    assert isinstance(m, Started) and m.tuning is not None and m.tuning["a_future_setting"] == 2
    del d["tuning"], d["worker"]  # a server from before these fields
    old = decode_server(json.dumps(d))
    assert isinstance(old, Started) and old.tuning is None and old.worker is None
    assert old.to_dict() == d


# --- mouths: every frame of one audio message in one message (start.mouths) -------------------


def _run(start: str, pcm: bytes, step: int) -> list[Any]:
    p = PublishProtocol("abc")
    out = p.receive(start)
    for off in range(0, len(pcm), step):
        out += p.receive(pcm[off : off + step])
    return out + p.receive('{"type":"end"}')


@pytest.mark.parametrize("step", [2, 640, 3202, 10**6])
def test_mouths_carry_the_same_frames_one_message_per_audio_message(step: int) -> None:
    pcm = speechlike(seconds=0.8 if step > 2 else 0.2).astype("<i2").tobytes()
    plain = _run(START, pcm, step)
    grouped = _run(START[:-1] + ',"mouths":true}', pcm, step)
    assert isinstance(grouped[0], Started) and grouped[0].mouths
    assert grouped[0].to_dict()["mouths"] is True and "mouths" not in plain[0].to_dict()
    assert all(not isinstance(m, Mouth) for m in grouped)
    batches = [m for m in grouped if isinstance(m, Mouths)]
    assert all(b.frames and b.session == "abc" for b in batches)  # never empty
    assert [f for b in batches for f in b.frames] == [m for m in plain if isinstance(m, Mouth)]
    assert grouped[-1] == plain[-1]  # ended counts frames, not messages
    # The server sends a mouths message for an audio message exactly when it decides
    # frames, in order: so there are at most as many as audio messages (+ the flush).
    assert len(batches) <= len(range(0, len(pcm), step)) + 1


def test_mouths_codecs_round_trip_and_match_the_frames() -> None:
    res = analyze_samples(speechlike(), 16000)
    ms = Mouths("s", tuple(Mouth.from_frame("s", f, OUTPUTS) for f in res.frames[:5]))
    d = ms.to_dict()
    assert d["type"] == "mouths" and d["frames"] == [f.to_dict() for f in res.frames[:5]]
    assert msgpack.unpackb(encode(ms, "msgpack")) == json.loads(encode(ms, "json")) == d
    assert decode_server(encode(ms, "msgpack")) == ms == decode_server(encode(ms, "json"))


@pytest.mark.parametrize(
    ("obj", "needle"),
    [
        ({"type": "mouths", "session": "s", "frames": []}, "no frames"),
        ({"type": "mouths", "session": "s", "frames": 3}, "frames=3"),
        ({"type": "mouths", "session": "s", "frames": [7]}, "frame=7"),
        ({"type": "mouths", "session": "s", "frames": [{"frame": 0}]}, "'sample'"),
        ({"type": "mouths", "frames": [{"frame": 0, "sample": 0, "time": 0}]}, "'session'"),
    ],
)
def test_bad_mouths_messages_are_named(obj: dict[str, Any], needle: str) -> None:
    with pytest.raises(ProtocolError, match=re.escape(needle)):
        decode_server(json.dumps(obj))


def test_start_mouths_must_be_a_boolean_and_is_sent_only_when_set() -> None:
    bad = START[:-1] + ',"mouths":1}'
    out = PublishProtocol("s").receive(bad)
    assert isinstance(out[0], Error) and out[0].code is ErrorCode.MALFORMED
    assert "mouths=1" in out[0].message
    assert "mouths" not in Start(16000).to_dict()
    assert Start(16000, mouths=True).to_dict()["mouths"] is True


def test_a_mouth_is_encoded_once_per_format() -> None:
    m = Mouth("s", 3, 2000, 0.125, {"key": 1, "lip_height": 0.5})
    first = encode(m, "msgpack")
    assert encode(m, "msgpack") is first  # the cached bytes, shared by every connection
    assert first == msgpack.packb(m.to_dict(), use_bin_type=True)
    assert encode(m, "json") == json.dumps(m.to_dict(), separators=(",", ":"))
    assert m == Mouth("s", 3, 2000, 0.125, {"key": 1, "lip_height": 0.5})  # cache not compared
