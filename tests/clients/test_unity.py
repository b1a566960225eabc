"""The Unity package's pure C# core, compiled with Mono's mcs and run against a real server.

Needs Mono (Debian: ``apt-get install -y mono-devel``, which brings ``mcs``, ``mono`` and
the BCL with System.Net.WebSockets). The MonoBehaviours in ``clients/unity/Runtime/*.cs``
need UnityEngine and are not compiled here.
"""

from __future__ import annotations

import asyncio
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from clientutil import EXAMPLES, LIPSTREAM, ROOT, WAIT, Lines, free_port, serve, stop

from harness import spawn
from lipstream import client
from lipstream.core.params import Params
from lipstream.core.protocol import (
    TUNING_FIELDS,
    Start,
    decode_client,
    default_session_factory,
    effective_tuning,
    parse_tuning_value,
)

CORE = ROOT / "clients" / "unity" / "Runtime" / "Core"
DRIVER = Path(__file__).parent / "unity" / "CoreTest.cs"


def tool(name: str) -> str:
    exe = shutil.which(name)
    assert exe, f"{name} is required by the Unity client tests (apt-get install -y mono-devel)"
    return exe


@pytest.fixture(scope="module")
def core_exe(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The core + test driver, compiled with warnings as errors."""
    out = tmp_path_factory.mktemp("unity") / "CoreTest.exe"
    sources = sorted(str(p) for p in CORE.glob("*.cs"))
    assert len(sources) >= 4, sources
    r = subprocess.run(
        [tool("mcs"), "-warnaserror+", "-r:System.dll", f"-out:{out}", *sources, str(DRIVER)],
        capture_output=True,
        text=True,
        timeout=WAIT * 3,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    return out


def run(exe: Path, *args: str) -> list[dict[str, Any]]:
    r = subprocess.run(
        [tool("mono"), str(exe), *args], capture_output=True, text=True, timeout=WAIT * 2
    )
    assert r.returncode == 0, r.stdout + r.stderr
    return [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]


def test_core_has_no_unityengine_dependency() -> None:
    for p in CORE.glob("*.cs"):
        text = p.read_text()
        assert "using UnityEngine" not in text and "UnityEngine." not in text, p
    asmdef = json.loads((CORE / "Lipstream.Core.asmdef").read_text())
    assert asmdef["noEngineReferences"] is True


def test_parses_every_golden_server_message_and_sends_the_golden_client_ones(
    core_exe: Path,
) -> None:
    lines = run(core_exe, "golden", str(EXAMPLES))
    parsed = {x["name"]: x["value"] for x in lines if x["kind"] == "parsed"}
    s2c = sorted(p.name for p in EXAMPLES.glob("s2c-*.json"))
    assert sorted(parsed) == s2c
    for name in s2c:
        # The C# message re-serialised from its typed fields: every field was understood.
        assert parsed[name] == json.loads((EXAMPLES / name).read_text()), name
    sent = {x["name"]: x["value"] for x in lines if x["kind"] == "sent"}
    c2s = sorted(p.name for p in EXAMPLES.glob("c2s-*.json"))
    assert sorted(sent) == c2s
    for name in c2s:
        assert sent[name] == json.loads((EXAMPLES / name).read_text()), name


def test_started_and_subscribed_expose_tuning_and_worker(core_exe: Path) -> None:
    """The v1 additions (started.tuning, started.worker, subscribed.worker) are typed fields."""
    lines = run(core_exe, "golden", str(EXAMPLES))
    typed = {x["name"]: x["value"] for x in lines if x["kind"] == "typed"}
    for name in ("s2c-started.json", "s2c-started-offline.json", "s2c-subscribed.json"):
        want = json.loads((EXAMPLES / name).read_text())
        assert isinstance(want["worker"], int), name  # the golden file carries the field
        assert typed[name]["worker"] == want["worker"], name
        if want["type"] == "started":
            assert want["tuning"] and typed[name]["tuning"] == want["tuning"], name
    assert typed["s2c-started.json"]["tuning"]["smoothing"] == 5


def accepted(msg: dict[str, Any]) -> Start:
    """The server's decoding of ``msg`` as JSON text; the engine's check of its settings."""
    start = decode_client(json.dumps(msg))
    assert isinstance(start, Start)
    default_session_factory(start)  # raises InvalidInput on a value the engine refuses
    return start


def with_types(value: Any) -> Any:
    """``value`` with the type of every scalar, so that 1 ≠ 1.0 ≠ True."""
    if isinstance(value, dict):
        return {k: with_types(v) for k, v in value.items()}
    return (type(value).__name__, value)


def test_tuning_settings_from_the_inspector_give_the_golden_start(core_exe: Path) -> None:
    lines = run(core_exe, "golden", str(EXAMPLES))
    (got,) = [x["value"] for x in lines if x["kind"] == "settings"]
    want = json.loads((EXAMPLES / "c2s-start-tuning.json").read_text())
    assert with_types(got) == with_types(want)
    assert accepted(got).tuning == want["tuning"]


#: Setting texts of ``TuningEntry.value`` (as of ``lipstream analyze --set``).
TEXTS = ["0.03", "9", " 9 ", "-2", "1e-3", "true", "false", "eq5", '"level"', "null"]
TEXTS += ["[1]", "{}", "NaN", "Infinity", "", "1e400", "x y"]


def test_tuning_settings(core_exe: Path) -> None:
    lines = run(core_exe, "tuning", *TEXTS)
    out = {(x["kind"], x["name"]): x["value"] for x in lines}
    # Nothing overridden: no tuning object, and no "tuning" field in start.
    assert out["none", "tuning"] is None and out["blank", "tuning"] is None
    assert "tuning" not in out["none", "start"] and accepted(out["none", "start"]).tuning == {}
    # Every toggle on: exactly the engine's tuning names, with its defaults, typed alike
    # (a C# double is written with ".0", an int without).
    defaults = effective_tuning(Params())
    assert set(out["all", "tuning"]) == set(TUNING_FIELDS)
    assert with_types(out["all", "tuning"]) == with_types(defaults)
    for name, kind in out["types", "tuning"].items():
        want_kind = {bool: "Boolean", int: "Int32", float: "Double", str: "String"}
        assert kind == want_kind[type(defaults[name])], name
    start = {"type": "start", "v": 1, "sample_rate": 16000, "format": "json"}
    assert accepted({**start, "tuning": out["all", "tuning"]}).tuning == defaults
    enums = out["enums", "tuning"]
    names = ("power", "quantiser", "closure_detect")
    assert [enums[k] for k in names] == ["fixed", "level", False]
    params = default_session_factory(accepted({**start, "tuning": enums})).params
    assert (params.power, params.quantiser, params.closure_detect) == ("fixed", "level", False)
    # Extra entries: names trimmed, blank ones skipped, values parsed, later ones win.
    extra = {"smoothing": 7, "quantiser": "level", "future_knob": True}
    assert with_types(out["extra", "tuning"]) == with_types(extra)
    # ParseValue reads a text as the server's --set / query parameters do.
    for text in TEXTS:
        assert with_types(out["parsed", text]) == with_types(parse_tuning_value(text)), text


def test_core_units(core_exe: Path) -> None:
    lines = run(core_exe, "units")
    assert sum(x["kind"] == "ok" for x in lines) >= 20
    errors = [x["value"] for x in lines if x["kind"] == "error"]
    assert "message needs field 'frame'" in errors


def analyze_frames(wav: Path, *args: str) -> list[dict[str, Any]]:
    r = subprocess.run(
        [*LIPSTREAM, "analyze", str(wav), *args], capture_output=True, text=True, timeout=WAIT
    )
    assert r.returncode == 0, r.stderr
    frames: list[dict[str, Any]] = json.loads(r.stdout)["frames"]
    return frames


def as_frame(mouth: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in mouth.items() if k not in ("type", "session")}


def same_frames(got: list[dict[str, Any]], want: list[dict[str, Any]]) -> None:
    """Every field the C# client understood equals the reference; key and lip_height included."""
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        g = as_frame(g)
        assert {"frame", "time", "sample", "key", "lip_height"} <= set(g)
        assert g == {k: w[k] for k in g}, (g, w)


def test_stream_a_wav_gives_the_frames_of_analyze(
    core_exe: Path, server_url: str, speech_path: Path
) -> None:
    lines = run(core_exe, "stream", server_url, str(speech_path))
    mouths = [x["value"] for x in lines if x["kind"] == "mouth"]
    ref = analyze_frames(speech_path)
    assert len(ref) > 20
    same_frames(mouths, ref)
    events = [x["value"] for x in lines if x["kind"] == "event"]
    assert [e["type"] for e in events] == ["started", "ended"]
    assert events[1]["frames"] == len(ref) and events[1]["reason"] == "end"
    assert events[0]["latency_samples"] > 0
    (states,) = [x for x in lines if x["kind"] == "states"]
    assert states["value"] == ["Connecting", "Open", "Ended"]


def test_stream_with_mouths_queues_the_same_frames(
    core_exe: Path, server_url: str, speech_path: Path
) -> None:
    """start.mouths: one mouths message per audio message, each frame queued as a Mouth."""
    lines = run(core_exe, "stream", server_url, str(speech_path), "mouths")
    ref = analyze_frames(speech_path)
    same_frames([x["value"] for x in lines if x["kind"] == "mouth"], ref)
    events = [x["value"] for x in lines if x["kind"] == "event"]
    assert [e["type"] for e in events] == ["started", "ended"]
    assert events[0]["mouths"] is True and events[1]["frames"] == len(ref)


def test_stream_with_tuning_gives_the_frames_of_analyze_with_those_settings(
    core_exe: Path, server_url: str, speech_path: Path
) -> None:
    """The C# Tuned() settings (fields, an enum, an extra entry) reach the engine."""
    settings = {"smoothing": 9, "tau1": 0.03, "quantiser": "level", "horizon": 2}
    lines = run(core_exe, "tuning")
    (tuned,) = [x["value"] for x in lines if x["kind"] == "tuned"]
    assert with_types(tuned) == with_types(settings)
    lines = run(core_exe, "stream", server_url, str(speech_path), "tuned")
    events = [x["value"] for x in lines if x["kind"] == "event"]
    assert [e["type"] for e in events] == ["started", "ended"]
    echo = events[0]["tuning"]
    assert {k: echo[k] for k in settings} == settings
    args = [a for k, v in settings.items() for a in ("--set", f"{k}={v}")]
    ref = analyze_frames(speech_path, *args)
    # The settings change this file's frames, so frames of the defaults would not pass.
    assert ref != analyze_frames(speech_path)
    same_frames([x["value"] for x in lines if x["kind"] == "mouth"], ref)


def test_subscriber_reconnects_until_the_server_is_up_then_gets_the_room(
    core_exe: Path, speech_path: Path
) -> None:
    port = free_port()
    url = f"ws://127.0.0.1:{port}"
    proc = spawn(
        [tool("mono"), str(core_exe), "subscribe", url, "unity-room"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    out = Lines(proc.stdout)
    try:
        out.until("^state Reconnecting$")  # nothing listens yet
        with serve(port):
            out.until("^subscribed$")
            result = asyncio.run(client.stream_file(url, speech_path, room="unity-room"))
            assert proc.wait(timeout=WAIT) == 0, proc.stderr.read() if proc.stderr else ""
    finally:
        stop(proc)
    rest: list[str] = []
    while (line := out.q.get(timeout=WAIT)) is not None:
        rest.append(line)
    mouths = [json.loads(x)["value"] for x in rest if x.startswith('{"kind":"mouth"')]
    same_frames(mouths, [m.frame_dict() for m in result.frames])
    assert {m["session"] for m in mouths} == {result.started.session}


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-v"]))
