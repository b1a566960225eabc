"""One definition per fact: the copies of a fact that cannot import it (data files, other
languages, the docs) agree with the one definition, and the code imports it."""

from __future__ import annotations

import inspect
import json
import re
from pathlib import Path

from lipstream import client, config
from lipstream.core import analyze, pcm, protocol, sets, visemes
from lipstream.core.params import DEFAULT_FPS, PAPER_FPS, Params
from lipstream.core.session import SessionConfig
from training import phones
from training import visemes as training_visemes

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "service" / "lipstream" / "data"


def _js_array(path: Path, name: str) -> list[str]:
    m = re.search(rf"export const {name} = Object\.freeze\(\[(.*?)\]\)", path.read_text(), re.S)
    assert m, f"{path}: no {name} array"
    return re.findall(r'"([a-z_]+)"', m.group(1))


def test_the_viseme_classes_have_one_definition() -> None:
    assert visemes.CLASSES is sets.VISEMES
    assert phones.VISEMES is sets.VISEMES
    assert len(sets.VISEMES) == 9 and sets.VISEMES[-1] == "silent"


def test_every_file_that_lists_the_viseme_classes_agrees() -> None:
    model = json.loads((DATA / "viseme_model.json").read_text())
    assert tuple(model["classes"]) == sets.VISEMES
    for table in sorted(DATA.glob("sets_*.json")):
        rows = json.loads(table.read_text())
        named = {k for k in rows if k in sets.VISEMES or k == sets.UNCLASSIFIED}
        if named:  # a table keyed by class names has a row for every class
            assert named == {*sets.VISEMES, sets.UNCLASSIFIED}, table.name
    for js in (
        ROOT / "service" / "lipstream" / "static" / "js" / "lipstream" / "lipstream.js",
        ROOT / "clients" / "js" / "src" / "lipstream.js",
    ):
        assert tuple(_js_array(js, "VISEMES")) == sets.VISEMES, js
    inventory = json.loads(phones.TABLE_PATH.read_text())["inventory"]
    used = {viseme for _kind, _open, viseme in inventory.values() if viseme is not None}
    assert used == set(sets.VISEMES)
    assert set(training_visemes.ABBR) == set(sets.VISEMES)
    spec = (ROOT / "PROTOCOL.md").read_text()
    row = next(line for line in spec.splitlines() if line.startswith("| `viseme` |"))
    listed = row.split("lip-shape class:")[1].split("(")[0]
    assert tuple(re.findall(r"`([a-z_]+)`", listed)) == sets.VISEMES


def test_encodings_and_sample_widths_are_the_engines() -> None:
    assert protocol.ENCODINGS is pcm.ENCODINGS
    assert protocol.SAMPLE_WIDTH is pcm.SAMPLE_WIDTH
    assert pcm.ENCODINGS == tuple(pcm.SAMPLE_WIDTH) == ("s16le", "f32le")


def test_the_default_outputs_are_one_set_in_wire_order() -> None:
    assert set(protocol.DEFAULT_OUTPUTS) == sets.DEFAULT_OUTPUTS
    assert protocol.Start(sample_rate=16000).outputs == protocol.DEFAULT_OUTPUTS
    assert list(protocol.DEFAULT_OUTPUTS) == [o for o in sets.OUTPUTS if o in sets.DEFAULT_OUTPUTS]
    assert SessionConfig().outputs == sets.DEFAULT_OUTPUTS


def test_the_default_fps_has_one_definition() -> None:
    assert DEFAULT_FPS == PAPER_FPS == 24
    assert Params().fps == SessionConfig().fps == protocol.Start(16000).fps == DEFAULT_FPS
    assert protocol.decode_client('{"type":"start","v":1,"sample_rate":16000}').fps == DEFAULT_FPS
    for fn in (analyze.analyze_samples, client.stream_samples):
        assert inspect.signature(fn).parameters["fps"].default == DEFAULT_FPS, fn
    src = (ROOT / "service" / "lipstream").rglob("*.py")
    literal = re.compile(r"fps\w*\s*(:\s*\w+\s*)?=\s*24\b|--fps.*default=24\b")
    found = [f"{p.name}:{i}" for p in src for i, s in enumerate(p.open(), 1) if literal.search(s)]
    assert not found, f"default fps written out again: {found}"


def test_the_servers_protocol_limits_are_the_protocols() -> None:
    """PROTOCOL.md, lipstream.core.protocol.Limits and a default server agree (one set of
    numbers: 256 KiB audio messages, 4096-byte control messages, 4 h of audio)."""
    lim = config.LimitsConfig().protocol_limits()
    assert lim == protocol.Limits() == protocol.DEFAULT_LIMITS
    assert lim.max_audio_bytes == 256 << 10 and lim.max_control_bytes == 4096
    spec = (ROOT / "PROTOCOL.md").read_text()
    assert "`max_control_bytes` (4096)" in spec and "`max_audio_bytes` (256 KiB)" in spec
