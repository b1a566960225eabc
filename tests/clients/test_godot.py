"""The Godot 4 addon: every .gd parses and lints (gdtoolkit), and its wire names match the
golden examples. Godot itself cannot run here, so these tests check syntax and style, read
the protocol names out of the source, and run the functions that build the ``start``
message and handle server messages translated into Python (``gdsubset``), with Python
stand-ins for the few Godot built-ins they call.

Needs gdtoolkit 4 (``pip install 'gdtoolkit>=4,<5'``), which provides gdparse and gdlint.
"""

from __future__ import annotations

import configparser
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import gdsubset
import pytest
from clientutil import EXAMPLES, ROOT, WAIT
from gdsubset import GArray, GDict, Signal

from lipstream.core.params import Params
from lipstream.core.protocol import (
    Start,
    decode_client,
    default_session_factory,
    effective_tuning,
)

GODOT = ROOT / "clients" / "godot"
ADDON = GODOT / "addons" / "lipstream"
GD_FILES = sorted(GODOT.rglob("*.gd"))
#: Mouth fields the addon reads that the golden mouth example (key, lip height) lacks:
#: the weight sets of PROTOCOL.md §Mouth.
FUTURE_MOUTH_FIELDS = {"oculus", "arkit"}


#: gdtoolkit caches its grammars in ``~/.cache/gdtoolkit`` (HOME's: it does not read
#: XDG_CACHE_HOME). Its tools run here with HOME in the clone (``artifacts/``, ignored by
#: git), so the suite leaves nothing in the user's home, and later runs load the grammars
#: from there.
GD_HOME = ROOT / "artifacts" / "gdtoolkit-home"


def gdtool(name: str) -> str:
    """The tool of this interpreter's gdtoolkit (the pinned one), else the one on PATH."""
    exe = shutil.which(name, path=str(Path(sys.executable).parent)) or shutil.which(name)
    assert exe, f"{name} is required by the Godot tests (pip install 'gdtoolkit>=4,<5')"
    return exe


def gdrun(name: str, *args: str) -> subprocess.CompletedProcess[str]:
    """``name args`` (gdparse, gdlint) with its cache under :data:`GD_HOME`."""
    GD_HOME.mkdir(parents=True, exist_ok=True)
    return subprocess.run(
        [gdtool(name), *args],
        capture_output=True,
        text=True,
        timeout=WAIT,
        env={**os.environ, "HOME": str(GD_HOME)},
    )


def golden(pattern: str) -> dict[str, dict[str, Any]]:
    return {p.name: json.loads(p.read_text()) for p in sorted(EXAMPLES.glob(pattern))}


def test_there_is_an_addon() -> None:
    assert {p.name for p in ADDON.glob("*.gd")} >= {"lipstream_client.gd", "lipstream_mouth.gd"}
    cfg = configparser.ConfigParser()
    cfg.read(ADDON / "plugin.cfg")
    script = cfg["plugin"]["script"].strip('"')
    assert (ADDON / script).is_file()
    assert cfg["plugin"]["name"].strip('"') == "lipstream"


@pytest.mark.parametrize("path", GD_FILES, ids=lambda p: str(p.relative_to(GODOT)))
def test_gdparse(path: Path) -> None:
    r = gdrun("gdparse", str(path))
    assert r.returncode == 0, r.stdout + r.stderr


def test_gdlint() -> None:
    r = gdrun("gdlint", *map(str, GD_FILES))
    assert r.returncode == 0, r.stdout + r.stderr
    # its grammar cache is the clone's (GD_HOME), not the user's home's
    assert list((GD_HOME / ".cache" / "gdtoolkit").glob("*/*.pickle")), list(GD_HOME.rglob("*"))


def source() -> str:
    return (ADDON / "lipstream_client.gd").read_text()


def function_body(text: str, name: str) -> str:
    m = re.search(rf"^func {name}\(.*?(?=^func |\Z)", text, re.S | re.M)
    assert m, f"no func {name} in the addon"
    return m.group(0)


def start_message(
    tuning: dict[str, Any], *, fps: int = 24, rate: int = 16000, mouths: bool = False
) -> Any:
    """``start_message()`` of the addon, run with these member values."""
    ns = gdsubset.load(
        source(),
        ["start_message", "tuning_message"],
        {"tuning": GDict(tuning), "fps": fps, "_publish_rate": lambda: rate, "mouths": mouths},
    )
    return ns["start_message"]()


def accepted(msg: dict[str, Any]) -> Start:
    """The server's decoding of ``msg`` as JSON text; the engine's check of its settings."""
    start = decode_client(json.dumps(msg))
    assert isinstance(start, Start)
    default_session_factory(start)  # raises InvalidInput on a value the engine refuses
    return start


def test_start_message_has_the_golden_fields_and_the_server_accepts_it() -> None:
    msg = start_message({}, fps=30, rate=48000)
    # Every field of the full golden start but "outputs" (left out: the server sends all).
    # No tuning set: no "tuning" field, so that servers from before it accept the start.
    assert set(msg) == set(golden("c2s-start.json")["c2s-start.json"]) - {"outputs"}
    start = accepted(msg)
    assert start.format == "json" and start.encoding == "s16le" and start.tuning == {}
    assert (start.sample_rate, start.fps) == (48000, 30)


def test_start_message_with_tuning_is_the_golden_one() -> None:
    want = golden("c2s-start-tuning.json")["c2s-start-tuning.json"]
    msg = start_message(want["tuning"])
    # The golden file leaves out the two fields whose defaults the addon always sends.
    assert (msg.pop("gender"), msg.pop("filter")) == ("auto", "streaming")
    assert msg == want
    assert accepted(msg).tuning == want["tuning"]


def test_tuning_whole_floats_go_out_as_integers() -> None:
    """Values as Godot holds them after JSON (all floats) or from the inspector (mixed)."""
    tuning = {"smoothing": 9.0, "horizon": 0.0, "tau1": 0.03, "lpc_cutoff_hz": 4000.0}
    tuning |= {"closure_detect": False, "quantiser": "level", "disk": 4}
    msg = start_message(tuning)
    sent = msg["tuning"]
    want = {"smoothing": 9, "horizon": 0, "tau1": 0.03, "lpc_cutoff_hz": 4000}
    want |= {"closure_detect": False, "quantiser": "level", "disk": 4}
    assert sent == want
    assert {k: type(v) for k, v in sent.items()} == {k: type(v) for k, v in want.items()}
    assert accepted(msg).tuning == want


def test_started_tuning_sent_back_is_accepted_with_the_same_settings() -> None:
    """``last_tuning`` of a session, set as ``tuning`` of the next: the same engine settings."""
    started = (EXAMPLES / "s2c-started.json").read_text()
    ns = handle(started)
    echo = ns["last_tuning"]
    assert {type(v) for v in echo.values()} == {float, bool, str}  # Godot's JSON numbers
    start = accepted(start_message(echo))
    params = default_session_factory(start).params
    assert effective_tuning(params) == json.loads(started)["tuning"]
    assert effective_tuning(params) == effective_tuning(Params())  # the golden ones: defaults


def handle(*texts: str) -> dict[str, Any]:
    """Run the addon's ``_handle`` on server text messages; returns its member namespace."""
    env: dict[str, Any] = {
        name: Signal() for name in ("started", "subscribed", "ended", "dropped", "failed")
    }
    env |= {
        "_queue": GArray(),
        "last_started": {},
        "last_tuning": GDict({"stale": 1.0}),  # from an earlier session
        "_backoff_s": 4.0,
        "backoff_initial_s": 0.5,
        "_set_state": lambda state: None,
        "_fail": lambda code, message: env["failed"].emit(code, message),
        "State": type("State", (), {"OPEN": 2, "ENDED": 4, "FAILED": 5}),
        "Mode": type("Mode", (), {"SUBSCRIBE": 0, "PUBLISH_MICROPHONE": 1}),
        "mode": 1,
        "_end_requested": False,
    }
    ns = gdsubset.load(source(), ["_handle"], env)
    for text in texts:
        ns["_handle"](text)
    return ns


def test_started_tuning_is_kept_in_last_tuning() -> None:
    for name in ("s2c-started.json", "s2c-started-offline.json"):
        text = (EXAMPLES / name).read_text()
        ns = handle(text)
        want = json.loads(text)
        assert want["tuning"] and ns["last_tuning"] == want["tuning"], name
        assert ns["last_started"] == want and ns["started"].calls == [(want,)], name
        assert ns["_backoff_s"] == 0.5, name
    # A server from before tuning: the last session's tuning does not linger.
    old = json.loads((EXAMPLES / "s2c-started.json").read_text())
    del old["tuning"]
    ns = handle((EXAMPLES / "s2c-started.json").read_text(), json.dumps(old))
    assert ns["last_tuning"] == {} and ns["last_started"] == old
    assert len(ns["started"].calls) == 2 and not ns["failed"].calls


def test_mouths_are_asked_for_only_when_set_and_queued_frame_by_frame() -> None:
    assert "mouths" not in start_message({})  # servers from before mouths refuse the field
    msg = start_message({}, mouths=True)
    assert msg["mouths"] is True and accepted(msg).mouths
    batch = golden("s2c-mouths.json")["s2c-mouths.json"]
    single = golden("s2c-mouth.json")["s2c-mouth.json"]
    ns = handle((EXAMPLES / "s2c-mouths.json").read_text())
    queued = [{k: v for k, v in m.items()} for m in ns["_queue"]]
    # Each frame becomes the mouth message it stands for (Godot's JSON: numbers as floats).
    want = [{"type": "mouth", "session": batch["session"], **f} for f in batch["frames"]]
    assert queued == want and len(queued) == 2
    assert queued[0] == single  # the first frame is the golden mouth message
    assert not ns["failed"].calls


def test_end_message_is_the_golden_one() -> None:
    m = re.search(r"JSON\.stringify\((\{\"type\": \"end\"\})\)", source())
    assert m and json.loads(m.group(1)) == golden("c2s-end.json")["c2s-end.json"]


def test_handles_exactly_the_golden_server_message_types() -> None:
    m = re.search(r"const SERVER_TYPES := (\[.*?\])", source())
    assert m
    declared = set(json.loads(m.group(1)))
    assert declared == {d["type"] for d in golden("s2c-*.json").values()}
    handled = set(re.findall(r'^\t\t"(\w+)":$', source(), re.M))  # the match arms
    assert handled == declared


def test_every_field_read_is_in_the_golden_examples() -> None:
    server = golden("s2c-*.json")
    all_keys = {k for d in server.values() for k in d}
    mouth_keys = set(server["s2c-mouth.json"]) | FUTURE_MOUTH_FIELDS
    reads = {"msg": set(), "frame": set()}
    for path in GD_FILES:
        text = path.read_text()
        for var in ("msg", "head", "frame"):
            found = re.findall(rf'\b{var}(?:\[|\.get\(|\.has\()"(\w+)"', text)
            reads["msg" if var == "msg" else "frame"].update(found)
    assert reads["msg"] and reads["frame"]
    assert reads["msg"] <= all_keys, reads["msg"] - all_keys
    assert reads["frame"] <= mouth_keys, reads["frame"] - mouth_keys
    assert {"frame", "time", "session", "key", "lip_height"} <= reads["frame"] | reads["msg"]


def test_endpoints_are_the_documented_ones() -> None:
    protocol = (ROOT / "PROTOCOL.md").read_text()
    body = function_body(source(), "endpoint")
    for path in re.findall(r'"(/v1/\w+)"', body):
        assert f"`{path}" in protocol, path
    for param in re.findall(r'"(\w+)=', body):
        assert f"{param}=" in protocol, param
