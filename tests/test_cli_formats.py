"""``lipstream analyze --format ...`` on real speech (espeak-ng), every format read back."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.io import wavfile

from lipstream.core import sets
from lipstream.core.analyze import analyze_samples
from lipstream.core.export import EXTENSIONS, FORMATS
from lipstream.wavfile import read_wav


def analyze(wav: Path, out: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "lipstream.cli", "analyze", str(wav), "-o", str(out), *args],
        capture_output=True,
        text=True,
    )


@pytest.fixture(scope="module")
def default_json(speech_path: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("cli") / "a.json"
    assert analyze(speech_path, out).returncode == 0
    doc: dict[str, Any] = json.loads(out.read_text(encoding="utf-8"))
    return doc


def test_json_gains_the_sets_and_keeps_the_contract(
    default_json: dict[str, Any], speech_path: Path
) -> None:
    x, rate = read_wav(speech_path)
    ref = analyze_samples(x, rate).to_json()
    assert {k: v for k, v in default_json.items() if k != "frames"} == {
        k: v for k, v in ref.items() if k != "frames"
    }
    assert len(default_json["frames"]) == len(ref["frames"]) > 0
    for got, old in zip(default_json["frames"], ref["frames"], strict=True):
        assert {k: got[k] for k in old} == old  # existing fields unchanged
        assert {"viseme", "oculus", "rhubarb", "arkit", "mouth_form", "live2d"} <= set(got)
        assert abs(sum(got["oculus"].values()) - 1.0) < 1e-9
    shapes = {f["rhubarb"] for f in default_json["frames"]}
    assert len(shapes) >= 3  # real speech opens and closes the mouth


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_format(
    fmt: str, speech_path: Path, tmp_path: Path, default_json: dict[str, Any]
) -> None:
    out = tmp_path / f"a.{EXTENSIONS[fmt]}"
    r = analyze(speech_path, out, "--format", fmt)
    assert r.returncode == 0, r.stderr
    with open(out, encoding="utf-8", newline="") as fh:  # keep CSV's CRLF
        text = fh.read()
    frames = default_json["frames"]
    fps = default_json["fps"]
    shapes = [f["rhubarb"] for f in frames]
    changes = [s for i, s in enumerate(shapes) if i == 0 or s != shapes[i - 1]]
    if fmt == "json":
        assert json.loads(text) == default_json
    elif fmt == "rhubarb-tsv":
        rows = list(csv.reader(io.StringIO(text), delimiter="\t"))
        assert [v for _, v in rows[:-1]] == changes and rows[-1][1] == "X"
    elif fmt == "rhubarb-json":
        doc = json.loads(text)
        assert doc["metadata"]["soundFile"] == str(speech_path.resolve())
        assert [c["value"] for c in doc["mouthCues"]] == changes
    elif fmt == "rhubarb-xml":
        root = ET.fromstring(text)
        assert root.findtext("metadata/soundFile") == str(speech_path.resolve())
        assert [c.text for c in root.iter("mouthCue")] == changes
    elif fmt == "moho":
        lines = text.splitlines()
        assert lines[0] == "MohoSwitch1"
        assert [ln.split(" ")[1] for ln in lines[1:-1]] == changes
        assert lines[-1].endswith(" X")
    elif fmt == "aejsx":
        keys = [f["key"] for f in frames]
        expected = [f"[{i}, {k}]" for i, k in enumerate(keys) if i == 0 or k != keys[i - 1]]
        assert f"var FPS = {fps};" in text
        assert ", ".join(expected) in text.replace(",\n        ", ", ")
        js = tmp_path / "a.js"
        js.write_text(text, encoding="utf-8")
        subprocess.run(["node", "--check", str(js)], check=True)
    elif fmt == "csv":
        assert text.endswith("\r\n")
        rows = list(csv.DictReader(io.StringIO(text, newline="")))
        assert [r["rhubarb"] for r in rows] == shapes
        assert [float(r["oculus.aa"]) for r in rows] == [f["oculus"]["aa"] for f in frames]
    else:  # pragma: no cover - a new format needs a check here
        raise AssertionError(fmt)


def test_outputs_and_preston_blair(speech_path: Path, tmp_path: Path) -> None:
    out = tmp_path / "a.json"
    assert analyze(speech_path, out, "--outputs", "key,arkit").returncode == 0
    frame = json.loads(out.read_text())["frames"][0]
    assert set(frame) == {"frame", "time", "sample", "key", "arkit"}
    dat = tmp_path / "a.dat"
    assert analyze(speech_path, dat, "--format", "moho", "--preston-blair").returncode == 0
    names = set(sets.tables().preston_blair.values())
    assert {ln.split(" ")[1] for ln in dat.read_text().splitlines()[1:]} <= names


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("--format", "moho9"), "moho9"),
        (("--outputs", "key,sparkle"), "sparkle"),
        (("--format", "csv", "--preston-blair"), "moho"),
    ],
)
def test_bad_options_exit_2_naming_the_value(
    speech_path: Path, tmp_path: Path, args: tuple[str, ...], needle: str
) -> None:
    r = analyze(speech_path, tmp_path / "x", *args)
    assert r.returncode == 2 and needle in r.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("fmt", FORMATS)
def test_the_file_path_in_pieces_equals_render_of_the_whole_json(fmt: str) -> None:
    """FileAnalysis (compact frames; JSON and CSV a chunk at a time; the cue formats
    from a timeline of shapes and keys) gives the bytes of export.render applied to the
    whole analyze JSON of the same frames, for a file of many chunks, resampled."""
    from lipstream.core.export import render
    from lipstream.files import JSON_CHUNK, FileAnalysis

    rng = np.random.default_rng(3)
    sr = 22050
    t = np.arange(int(sr * 50.0)) / sr  # 1200 frames: chunks of JSON_CHUNK, and a rest
    gate = (np.sin(2 * np.pi * 2.3 * t) > 0).astype(np.float64)
    x = gate * 0.5 * np.sin(2 * np.pi * 140 * t) * (1 + 0.6 * np.sin(2 * np.pi * 900 * t))
    pcm = np.clip((x + 0.01 * rng.standard_normal(t.size)) * 20000, -32768, 32767)
    buf = io.BytesIO()
    wavfile.write(buf, sr, pcm.astype("<i2"))
    body = buf.getvalue()
    outputs = frozenset({"key", "viseme", "arkit"}) if fmt in ("json", "csv") else None
    kw: dict[str, Any] = {} if outputs is None else {"outputs": outputs}
    fa = FileAnalysis("x", format=fmt, fps=30, **kw)
    for i in range(0, len(body), 5000):
        fa.push(body[i : i + 5000])
    result = fa.finish()
    assert len(result.frames) > 4 * JSON_CHUNK and len(result.frames) % JSON_CHUNK
    pieces = list(fa.chunks(result, "/a/b.wav", preston_blair=fmt == "moho"))
    assert len(pieces) > 4 or fmt not in ("json", "csv")
    want, _ = render(
        result.to_json(),
        fmt,
        "/a/b.wav",
        outputs=outputs or sets.OUTPUTS,
        preston_blair=fmt == "moho",
    )
    assert b"".join(pieces) == want.encode("utf-8")
