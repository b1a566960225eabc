"""The Godot 4 addon: every .gd parses and lints (gdtoolkit), and its wire names match the
golden examples. Godot itself cannot run here, so the GDScript is never executed: these
tests check syntax and style, and read the protocol names out of the source.

Needs gdtoolkit 4 (``pip install 'gdtoolkit>=4,<5'``), which provides gdparse and gdlint.
"""

from __future__ import annotations

import ast
import configparser
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from clientutil import EXAMPLES, ROOT, WAIT

from lipstream.core.protocol import Start, decode_client

GODOT = ROOT / "clients" / "godot"
ADDON = GODOT / "addons" / "lipstream"
GD_FILES = sorted(GODOT.rglob("*.gd"))
#: Mouth fields that the addon reads before any golden example has them (issue 4's sets).
FUTURE_MOUTH_FIELDS = {"oculus", "arkit"}


def gdtool(name: str) -> str:
    exe = shutil.which(name) or shutil.which(name, path=str(Path(sys.executable).parent))
    assert exe, f"{name} is required by the Godot tests (pip install 'gdtoolkit>=4,<5')"
    return exe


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
    r = subprocess.run([gdtool("gdparse"), str(path)], capture_output=True, text=True, timeout=WAIT)
    assert r.returncode == 0, r.stdout + r.stderr


def test_gdlint() -> None:
    r = subprocess.run(
        [gdtool("gdlint"), *map(str, GD_FILES)], capture_output=True, text=True, timeout=WAIT
    )
    assert r.returncode == 0, r.stdout + r.stderr


def source() -> str:
    return (ADDON / "lipstream_client.gd").read_text()


def function_body(text: str, name: str) -> str:
    m = re.search(rf"^func {name}\(.*?(?=^func |\Z)", text, re.S | re.M)
    assert m, f"no func {name} in the addon"
    return m.group(0)


def test_start_message_has_the_golden_fields_and_the_server_accepts_it() -> None:
    body = function_body(source(), "start_message")
    literal = body[body.index("return {") + len("return ") :].strip()
    # GDScript → Python literal: the two computed values get sample values.
    literal = literal.replace("_publish_rate()", "16000").replace(": fps,", ": 24,")
    literal = re.sub(r"\bnull\b", "None", literal)
    msg = ast.literal_eval(literal)
    # Every field of the full golden start but "outputs" (left out: the server sends all).
    assert set(msg) == set(golden("c2s-start.json")["c2s-start.json"]) - {"outputs"}
    start = decode_client(json.dumps(msg))
    assert isinstance(start, Start) and start.format == "json" and start.encoding == "s16le"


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
