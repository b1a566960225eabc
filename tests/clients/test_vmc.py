"""``lipstream vmc``: a room's mouth states reach a VMC receiver as OSC, in order and complete."""

from __future__ import annotations

import asyncio
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from clientutil import LIPSTREAM, WAIT, Lines, free_port, serve, stop
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import BlockingOSCUDPServer

from harness import spawn
from lipstream import client, vmc
from lipstream.cli import main


class OscReceiver:
    """A python-osc UDP server on loopback that records every message, in arrival order."""

    def __init__(self) -> None:
        self.got: list[tuple[str, list[Any]]] = []
        d = Dispatcher()
        d.set_default_handler(lambda address, *args: self.got.append((address, list(args))))
        # Blocking (one thread): messages are handled in the order they arrive.
        self.server = BlockingOSCUDPServer(("127.0.0.1", 0), d)
        self.port = int(self.server.server_address[1])
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def wait_for(self, n: int) -> list[tuple[str, list[Any]]]:
        deadline = time.monotonic() + WAIT
        while len(self.got) < n and time.monotonic() < deadline:
            time.sleep(0.05)
        return list(self.got)

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def receiver() -> Iterator[OscReceiver]:
    r = OscReceiver()
    yield r
    r.close()


def start_bridge(
    url: str, room: str, port: int, *extra: str
) -> tuple[subprocess.Popen[str], Lines]:
    proc = spawn(
        [*LIPSTREAM, "vmc", "--url", url, "--room", room, "--to", f"127.0.0.1:{port}", *extra],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
    )
    assert proc.stderr is not None
    return proc, Lines(proc.stderr)


def expected(frames: list[dict[str, Any]], vrm: str = "0") -> list[tuple[str, list[Any]]]:
    out: list[tuple[str, list[Any]]] = []
    for f in frames:
        out += vmc.vmc_messages(vmc.vowel_weights(f), vrm)
    return out + vmc.closed_messages(vrm)


def assert_same(got: list[tuple[str, list[Any]]], want: list[tuple[str, list[Any]]]) -> None:
    assert [a for a, _ in got] == [a for a, _ in want]
    assert [args[:1] for _, args in got] == [args[:1] for _, args in want]  # blendshape names
    for (_, g), (_, w) in zip(got, want, strict=True):
        if w:  # OSC floats are float32
            assert g[1] == pytest.approx(w[1], abs=1e-6)


def test_room_mouth_states_arrive_as_vmc_blendshapes_in_order(
    server_url: str, receiver: OscReceiver, speech_path: Path
) -> None:
    proc, err = start_bridge(server_url, "vmc-1", receiver.port)
    try:
        err.until("subscribed to room 'vmc-1'")
        result = asyncio.run(client.stream_file(server_url, speech_path, room="vmc-1"))
        frames = [m.frame_dict() for m in result.frames]
        assert len(frames) > 20
        # The bridge paces frames at their audio time and closes the mouth after `ended`;
        # it runs until we stop it.
        want = expected(frames)
        receiver.wait_for(len(want))
    finally:
        stop(proc)  # SIGTERM
    got = receiver.wait_for(len(want) + 6)
    assert_same(got[: len(want)], want)
    assert any(args[1] > 0.5 for a, args in got if a == vmc.BLEND_VAL and args[0] == "A")
    # On exit the mouth is closed once more.
    assert got[len(want) :] == vmc.closed_messages()


def test_count_stops_the_bridge_and_vrm1_names(
    server_url: str, receiver: OscReceiver, speech_path: Path
) -> None:
    proc, err = start_bridge(server_url, "vmc-2", receiver.port, "--count", "10", "--vrm", "1")
    try:
        err.until("subscribed")
        result = asyncio.run(client.stream_file(server_url, speech_path, room="vmc-2"))
        assert proc.wait(timeout=WAIT) == 0
    finally:
        stop(proc)
    frames = [m.frame_dict() for m in result.frames[:10]]
    want = [m for f in frames for m in vmc.vmc_messages(vmc.vowel_weights(f), "1")]
    want += vmc.closed_messages("1")
    assert_same(receiver.wait_for(len(want)), want)
    assert {args[0] for a, args in want if a == vmc.BLEND_VAL} == {"aa", "ih", "ou", "ee", "oh"}


def test_bridge_retries_until_the_server_is_up(receiver: OscReceiver, speech_path: Path) -> None:
    port = free_port()
    url = f"ws://127.0.0.1:{port}"
    proc, err = start_bridge(url, "vmc-3", receiver.port, "--count", "5", "--no-pace")
    try:
        err.until("retrying")
        with serve(port):
            err.until("subscribed")
            asyncio.run(client.stream_file(url, speech_path, room="vmc-3"))
            assert proc.wait(timeout=WAIT) == 0
    finally:
        stop(proc)
    got = receiver.wait_for(5 * 6 + 6)
    assert [a for a, _ in got].count(vmc.BLEND_APPLY) == 6


def test_weights_from_oculus_visemes_or_mouth_opening() -> None:
    oculus = {"sil": 0.1, "aa": 0.5, "ih": 0.1, "ou": 0.1, "E": 0.1, "oh": 0.1}
    w = vmc.vowel_weights({"key": 2, "lip_height": 0.9, "oculus": oculus})
    assert w == {"A": 0.5, "I": 0.1, "U": 0.1, "E": 0.1, "O": 0.1}
    assert vmc.vowel_weights({"key": 1, "lip_height": 0.25}) == {
        "A": 0.25,
        "I": 0.0,
        "U": 0.0,
        "E": 0.0,
        "O": 0.0,
    }
    assert vmc.vowel_weights({"key": 1})["A"] == 0.5
    assert vmc.vowel_weights({"lip_height": 7.0})["A"] == 1.0
    msgs = vmc.vmc_messages(vmc.vowel_weights({"key": 2}))
    assert msgs == [
        ("/VMC/Ext/Blend/Val", ["A", 1.0]),
        ("/VMC/Ext/Blend/Val", ["I", 0.0]),
        ("/VMC/Ext/Blend/Val", ["U", 0.0]),
        ("/VMC/Ext/Blend/Val", ["E", 0.0]),
        ("/VMC/Ext/Blend/Val", ["O", 0.0]),
        ("/VMC/Ext/Blend/Apply", []),
    ]


def test_pacer_plays_frames_at_their_audio_time() -> None:
    p = vmc.Pacer(delay_s=0.1)
    assert p.due("s1", 0.0, now=100.0) == 100.1
    assert p.due("s1", 1.0, now=100.0) == pytest.approx(101.1)  # burst: played out later
    assert p.due("s1", 1.5, now=105.0) == 105.0  # late: at once, never in the past
    assert p.due("s2", 3.0, now=200.0) == pytest.approx(200.1)  # a new session re-anchors


@pytest.mark.parametrize("bad", ["nowhere", "host:0", "host:x", ":5"])
def test_bad_target_is_usage_error(bad: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["vmc", "--room", "r", "--to", bad]) == 2
    assert repr(bad) in capsys.readouterr().err
