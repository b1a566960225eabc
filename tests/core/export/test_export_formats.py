"""Every export read back by an independent parser: the frames and cues survive.

Expected values are derived from the input frames (frame i starts at i/fps s, its
Rhubarb shape is :func:`sets.rhubarb_shape` of its class, key, lip height and mouth form), never
copied from a writer's output.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import shutil
import subprocess
import xml.etree.ElementTree as ET
from fractions import Fraction
from pathlib import Path
from typing import Any

import pytest

from lipstream.core import sets
from lipstream.core.errors import InvalidInput
from lipstream.core.export import EXTENSIONS, FORMATS, MEDIA_TYPES, enrich, render
from lipstream.core.params import ALLOWED_FPS

HARNESS = Path(__file__).with_name("ae_harness.js")
TRICKY_PATH = '/tmp/dïalog "take" 2 & <b>\\\'s\tfile\u2028.wav'


def shape_of(f: dict[str, Any]) -> str:
    return sets.rhubarb_shape(f.get("viseme"), f["key"], f["lip_height"], f.get("mouth_form"))


def inside(result: dict[str, Any]) -> list[dict[str, Any]]:
    """Frames starting before the end of the audio."""
    return [f for f in result["frames"] if f["frame"] / result["fps"] < result["duration_s"]]


def duration_cs(result: dict[str, Any]) -> int:
    return math.floor(result["duration_s"] * 100 + 1e-9)


def cs_start(index: int, fps: int) -> int:
    """Frame start in centiseconds, rounded half up (exact fractions)."""
    return math.floor(Fraction(100 * index, fps) + Fraction(1, 2))


def shape_at(cues: list[tuple[float, float, str]], t: float) -> str:
    for start, end, value in cues:
        if start <= t < end:
            return value
    raise AssertionError(f"no cue at {t}")


def check_cues(result: dict[str, Any], cues: list[tuple[float, float, str]]) -> None:
    """Contiguous cues from 0 to the truncated duration, each frame's shape in place."""
    assert cues[0][0] == 0.0
    assert cues[-1][1] == duration_cs(result) / 100
    for (_, end, v), (start, _, w) in itertools.pairwise(cues):
        assert end == start and v != w
    assert all(s < e for s, e, _ in cues)
    for f in inside(result):
        t = cs_start(f["frame"], result["fps"]) / 100
        if t < cues[-1][1]:
            assert shape_at(cues, t) == shape_of(f), f


# --- Rhubarb -------------------------------------------------------------------------


def test_rhubarb_tsv_round_trip(result: dict[str, Any]) -> None:
    text, media = render(result, "rhubarb-tsv", "/x.wav")
    assert media == "text/tab-separated-values"
    rows = list(csv.reader(io.StringIO(text), delimiter="\t"))
    assert all(len(r) == 2 for r in rows)
    times = [float(t) for t, _ in rows]
    assert all(len(t.split(".")[1]) == 2 for t, _ in rows)  # Rhubarb's two decimals
    *body, last = rows
    assert last[1] == "X" and float(last[0]) == duration_cs(result) / 100
    assert times == sorted(times)
    cues = [(times[i], times[i + 1], v) for i, (_, v) in enumerate(body)]
    check_cues(result, cues)


def test_rhubarb_json_round_trip(result: dict[str, Any]) -> None:
    text, media = render(result, "rhubarb-json", TRICKY_PATH)
    assert media == "application/json"
    doc = json.loads(text)
    assert doc["metadata"] == {"soundFile": TRICKY_PATH, "duration": duration_cs(result) / 100}
    cues = [(c["start"], c["end"], c["value"]) for c in doc["mouthCues"]]
    assert all(set(c) == {"start", "end", "value"} for c in doc["mouthCues"])
    check_cues(result, cues)
    assert text.isascii()  # escapeJsonString writes \\uXXXX for non-ASCII


def test_rhubarb_xml_round_trip(result: dict[str, Any]) -> None:
    text, media = render(result, "rhubarb-xml", TRICKY_PATH)
    assert media == "application/xml"
    assert text.startswith('<?xml version="1.0" encoding="utf-8"?>\n<rhubarbResult>\n')
    root = ET.fromstring(text.encode("utf-8"))
    assert root.tag == "rhubarbResult"
    assert [c.tag for c in root] == ["metadata", "mouthCues"]
    assert root.findtext("metadata/soundFile") == TRICKY_PATH
    assert float(root.findtext("metadata/duration") or "") == duration_cs(result) / 100
    cues = [
        (float(c.attrib["start"]), float(c.attrib["end"]), c.text or "")
        for c in root.iterfind("mouthCues/mouthCue")
    ]
    check_cues(result, cues)


def test_rhubarb_formats_agree(result: dict[str, Any]) -> None:
    doc = json.loads(render(result, "rhubarb-json", None)[0])
    root = ET.fromstring(render(result, "rhubarb-xml", None)[0])
    tsv = list(csv.reader(io.StringIO(render(result, "rhubarb-tsv", None)[0]), delimiter="\t"))
    from_json = [(c["start"], c["value"]) for c in doc["mouthCues"]]
    from_xml = [(float(c.attrib["start"]), c.text) for c in root.iter("mouthCue")]
    from_tsv = [(float(t), v) for t, v in tsv[:-1]]
    assert from_json == from_xml == from_tsv
    assert root.findtext("metadata/soundFile") == "" and doc["metadata"]["soundFile"] == ""


def test_frame_starts_are_distinct_centiseconds_at_every_fps(make: Any) -> None:
    for fps in ALLOWED_FPS:
        r = make(n=2 * fps, fps=fps, seed=fps)
        r["frames"] = [dict(f, key=f["frame"] % 3, viseme=None) for f in r["frames"]]
        tsv = list(csv.reader(io.StringIO(render(r, "rhubarb-tsv", None)[0]), delimiter="\t"))
        times = [float(t) for t, _ in tsv]
        assert times == sorted(set(times))  # every frame is a cue of its own


def test_the_last_centisecond_of_audio_is_not_a_cue(make: Any) -> None:
    r = make(n=25, fps=24, extra_s=0.0)
    r["duration_s"] = 1.005  # frame 24 starts at 1.00 s: inside the audio, not its 1.00 s
    r["frames"][24].update(key=2, lip_height=1.0, viseme="neutral")
    r["frames"][23].update(key=0, lip_height=0.0, viseme="silent")
    doc = json.loads(render(r, "rhubarb-json", None)[0])
    assert doc["metadata"]["duration"] == 1.0
    assert doc["mouthCues"][-1]["end"] == 1.0 and doc["mouthCues"][-1]["value"] == "X"
    assert all(c["start"] < 1.0 for c in doc["mouthCues"])


def test_empty_animation(make: Any) -> None:
    r = make(n=0)
    r["duration_s"] = 0.0
    assert render(r, "rhubarb-tsv", None)[0] == "0.00\tX\n"
    doc = json.loads(render(r, "rhubarb-json", None)[0])
    assert doc["mouthCues"] == [{"start": 0.0, "end": 0.0, "value": "X"}]
    root = ET.fromstring(render(r, "rhubarb-xml", None)[0])
    assert [(c.attrib, c.text) for c in root.iter("mouthCue")] == [
        ({"start": "0.00", "end": "0.00"}, "X")
    ]
    assert render(r, "moho", None)[0] == "MohoSwitch1\n1 X\n"


# --- Moho ----------------------------------------------------------------------------


def read_moho(text: str) -> list[tuple[int, str]]:
    lines = text.splitlines()
    assert lines[0] == "MohoSwitch1"
    out = []
    for line in lines[1:]:
        frame, shape = line.split(" ")
        out.append((int(frame), shape))
    return out


@pytest.mark.parametrize("preston_blair", [False, True])
def test_moho_round_trip(result: dict[str, Any], preston_blair: bool) -> None:
    text, media = render(result, "moho", None, preston_blair=preston_blair)
    assert media == "text/plain"
    switches = read_moho(text)
    names = sets.tables().preston_blair
    if preston_blair:
        back = {v: k for k, v in names.items()}
        switches = [(f, back[s]) for f, s in switches]
    frames = [f for f, _ in switches]
    assert frames[0] == 1 and frames == sorted(set(frames))
    end_frame, end_shape = switches[-1]
    assert end_shape == "X"
    assert end_frame == max(1 + math.floor(result["duration_s"] * result["fps"]), frames[-2] + 1)
    shown = ""
    by_frame = dict(switches[:-1])
    for f in inside(result):
        shown = by_frame.get(f["frame"] + 1, shown)  # Moho frames are 1-based
        assert shown == shape_of(f)
    for (_, a), (_, b) in itertools.pairwise(switches[:-1]):
        assert a != b  # changes only


def test_preston_blair_names_are_rhubarbs() -> None:
    assert sets.tables().preston_blair == {
        "A": "MBP",
        "B": "etc",
        "C": "E",
        "D": "AI",
        "E": "O",
        "F": "U",
        "G": "FV",
        "H": "L",
        "X": "rest",
    }  # fmt: skip  (rhubarb/src/exporters/dat-exporter.cpp)


# --- After Effects -------------------------------------------------------------------


def node() -> str:
    exe = shutil.which("node")
    assert exe, "node is required by the tests (a JavaScript parser for the .jsx)"
    return exe


def run_harness(path: Path, scenario: str) -> dict[str, Any]:
    out = subprocess.run(
        [node(), str(HARNESS), str(path), scenario], check=True, capture_output=True, text=True
    )
    data: dict[str, Any] = json.loads(out.stdout)
    return data


def test_aejsx_is_es3_javascript(result: dict[str, Any], tmp_path: Path) -> None:
    text, media = render(result, "aejsx", TRICKY_PATH)
    assert media == "text/javascript"
    path = tmp_path / "mouth.js"  # node --check goes by the extension
    path.write_text(text, encoding="utf-8")
    subprocess.run([node(), "--check", str(path)], check=True)
    # ExtendScript is ES3: parse with node's own acorn at ecmaVersion 3
    es3 = (
        "const a = require('internal/deps/acorn/acorn/dist/acorn');"
        "a.parse(require('fs').readFileSync(process.argv[1], 'utf8'), {ecmaVersion: 3});"
    )
    subprocess.run([node(), "--expose-internals", "-e", es3, str(path)], check=True)


def test_aejsx_keys_the_time_remap(result: dict[str, Any], tmp_path: Path) -> None:
    path = tmp_path / "mouth.jsx"
    path.write_text(render(result, "aejsx", TRICKY_PATH)[0], encoding="utf-8")
    log = run_harness(path, "ok")
    assert log["remapEnabled"] is True
    assert log["undo"] == ["begin lipstream mouth keys", "end"]
    keys = log["keys"]
    assert [h for _, h in log["holds"]] == [True] * len(keys)
    assert len(log["alerts"]) == 1 and TRICKY_PATH in log["alerts"][0]
    fps = result["fps"]
    frames = [round(k["t"] * fps, 6) for k in keys]
    assert frames == sorted(set(frames)) and frames[0] == 0
    assert all(f == int(f) for f in frames)
    images = [round(k["image"], 6) for k in keys]
    assert all(a != b for a, b in itertools.pairwise(images))  # changes only
    shown = None
    by_frame = dict(zip([int(f) for f in frames], images, strict=True))
    for f in inside(result):
        shown = by_frame.get(f["frame"], shown)
        assert shown == f["key"]


@pytest.mark.parametrize("scenario", ["nocomp", "twolayers", "noremap"])
def test_aejsx_says_what_to_select(scenario: str, tmp_path: Path, make: Any) -> None:
    path = tmp_path / "mouth.jsx"
    path.write_text(render(make(n=10), "aejsx", None)[0], encoding="utf-8")
    log = run_harness(path, scenario)
    assert len(log["alerts"]) == 1 and "Select first" in log["alerts"][0]
    assert log["keys"] == [] and log["undo"] == [] and log["remapEnabled"] is False


# --- CSV and JSON --------------------------------------------------------------------


def test_csv_round_trip(result: dict[str, Any]) -> None:
    text, media = render(result, "csv", None)
    assert media == "text/csv"
    rows = list(csv.DictReader(io.StringIO(text, newline="")))
    full = enrich(result)["frames"]
    assert len(rows) == len(full)
    for row, f in zip(rows, full, strict=True):
        flat: dict[str, Any] = {}
        for k, v in f.items():
            if isinstance(v, dict):
                flat.update({f"{k}.{n}": w for n, w in v.items()})
            else:
                flat[k] = v
        assert set(row) == set(flat)
        for k, v in flat.items():
            if v is None:
                assert row[k] == ""
            elif isinstance(v, str):
                assert row[k] == v
            else:
                assert float(row[k]) == v, k
    assert {"oculus.aa", "arkit.jawOpen", "live2d.ParamMouthForm", "rhubarb"} <= set(rows[0])


def test_csv_and_json_follow_outputs(result: dict[str, Any]) -> None:
    text, _ = render(result, "csv", None, outputs=["lip_height", "rhubarb"])
    header = next(csv.reader(io.StringIO(text)))
    assert header == ["frame", "time", "sample", "lip_height", "rhubarb"]
    doc = json.loads(render(result, "json", None, outputs=["oculus"])[0])
    assert set(doc["frames"][0]) == {"frame", "time", "sample", "oculus"}


def test_json_is_the_analyze_json_with_the_sets(result: dict[str, Any]) -> None:
    text, media = render(result, "json", None)
    assert media == "application/json" and text.endswith("}\n")
    doc = json.loads(text)
    assert {k: v for k, v in doc.items() if k != "frames"} == {
        k: v for k, v in result.items() if k != "frames"
    }
    for got, f in zip(doc["frames"], result["frames"], strict=True):
        # kept as they were (a null mouth_form, no heard form, becomes the class's)
        assert {k: got[k] for k in f if f[k] is not None or k != "mouth_form"} == {
            k: v for k, v in f.items() if v is not None or k != "mouth_form"
        }
        form = f.get("mouth_form")
        fields = sets.frame_fields(
            f.get("viseme"), f["key"], f["lip_height"], sets.DEFAULT_OUTPUTS, form
        )
        assert {k: got[k] for k in fields} == fields
        if form is not None:
            assert got["mouth_form"] == got["live2d"]["ParamMouthForm"] == form
    assert enrich(doc) == doc  # enriching twice changes nothing


def test_the_sets_take_the_width_from_the_frames_mouth_form(make: Any) -> None:
    """A frame's heard mouth_form, not its class, decides the width of every set
    derived from it, in the JSON and in the cue formats (Rhubarb's shapes)."""
    r = make(n=48, fps=24, seed=5)
    rounded = dict(r, frames=[dict(f, mouth_form=-0.9) for f in r["frames"]])
    spread = dict(r, frames=[dict(f, mouth_form=0.9) for f in r["frames"]])
    for doc, gone in ((rounded, "mouthSmileLeft"), (spread, "mouthPucker")):
        frames = json.loads(render(doc, "json", None)[0])["frames"]
        assert all(f["arkit"][gone] == 0.0 for f in frames)
        assert all(f["live2d"]["ParamMouthForm"] == doc["frames"][0]["mouth_form"] for f in frames)
    tsv = render(rounded, "rhubarb-tsv", None)[0]
    opened = [
        f for f in r["frames"] if sets.rhubarb_shape(f["viseme"], f["key"], 0.5, 0.0) not in "AGX"
    ]
    assert opened and "F" in tsv and "E" not in tsv.split()
    bad = dict(r, frames=[dict(f, mouth_form="round") for f in r["frames"]])
    with pytest.raises(InvalidInput, match="mouth_form='round'"):
        render(bad, "json", None)
    with pytest.raises(InvalidInput, match="mouth_form='round'"):
        render(bad, "rhubarb-tsv", None)


def test_every_format_has_a_type_and_an_extension() -> None:
    assert set(MEDIA_TYPES) == set(EXTENSIONS) == set(FORMATS)


def test_bad_requests_are_named(make: Any) -> None:
    r = make(n=5)
    with pytest.raises(InvalidInput, match="format='moho9'"):
        render(r, "moho9", None)
    with pytest.raises(InvalidInput, match="sparkle"):
        render(r, "json", None, outputs=["key", "sparkle"])
    with pytest.raises(InvalidInput, match="moho"):
        render(r, "rhubarb-tsv", None, preston_blair=True)
    bad = dict(r, frames=[dict(f, frame=f["frame"] + 1) for f in r["frames"]])
    with pytest.raises(InvalidInput, match=r"frames\[0\].frame=1"):
        render(bad, "rhubarb-tsv", None)
    with pytest.raises(InvalidInput, match="fps=0"):
        render(dict(r, fps=0), "moho", None)
    with pytest.raises(InvalidInput, match="viseme='wide'"):
        render(dict(r, frames=[dict(f, viseme="wide") for f in r["frames"]]), "csv", None)
