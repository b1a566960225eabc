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

from lipstream import client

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


def test_core_units(core_exe: Path) -> None:
    lines = run(core_exe, "units")
    assert sum(x["kind"] == "ok" for x in lines) >= 20
    errors = [x["value"] for x in lines if x["kind"] == "error"]
    assert "message needs field 'frame'" in errors


def analyze_frames(wav: Path) -> list[dict[str, Any]]:
    r = subprocess.run(
        [*LIPSTREAM, "analyze", str(wav)], capture_output=True, text=True, timeout=WAIT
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


def test_subscriber_reconnects_until_the_server_is_up_then_gets_the_room(
    core_exe: Path, speech_path: Path
) -> None:
    port = free_port()
    url = f"ws://127.0.0.1:{port}"
    proc = subprocess.Popen(
        [tool("mono"), str(core_exe), "subscribe", url, "unity-room"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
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
