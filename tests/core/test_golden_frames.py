"""Golden frames: the engine's output on four natural recordings, pinned.

Each file in ``tests/core/golden/`` holds, for one short recording of
``training/data/natural`` (English at 16 and 48 kHz, Mandarin, Japanese), the
``lipstream analyze`` JSON of the streaming filter (the server's default), of the
offline filter and of the paper's reference filter. The test analyses the recordings
again and fails on any difference: a key image, a viseme class, a frame count, a header
field, or a lip height off by more than rounding.

The golden files change only on purpose. After a deliberate change to the engine,
regenerate them from the repository root and review the diff::

    python tests/core/test_golden_frames.py

then commit them with the reason for the change in the commit message (which figures
of ``bench/RESULTS.md`` it moves, or why it moves none).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

if __name__ == "__main__":  # run as the regeneration script: tests/ holds harness.py
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from harness import deadline
from lipstream.core.analyze import analyze_samples
from lipstream.wavfile import read_wav

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = Path(__file__).with_name("golden")
NATURAL = "training/data/natural"
#: name → (recording, language). Short, one speaker each, different languages and rates.
RECORDINGS: dict[str, tuple[str, str]] = {
    "en-mfa-michael": (f"{NATURAL}/mfa_tests/mfa_michael.wav", "en"),
    "en-bobby-48k": (f"{NATURAL}/praatio_bobby/bobby.wav", "en"),
    "cmn-aishell3-ssb1624": (f"{NATURAL}/charsiu_aishell3/SSB16240001_16k.wav", "cmn"),
    "ja-object-teaching-16-2": (f"{NATURAL}/object_teaching_ja/16_2_16k.wav", "ja"),
}
#: run → settings of ``analyze_samples``. The weight sets are left out: they are tables
#: applied to (viseme, key, lip height), pinned by tests/core/test_sets.py and the export
#: golden files.
RUNS: dict[str, dict[str, Any]] = {
    "streaming": {"filter": "streaming", "outputs": frozenset({"viseme"})},
    "offline": {"filter": "offline", "outputs": frozenset({"viseme"})},
    "reference": {"filter": "reference", "outputs": frozenset()},
}
#: Lip heights are rounded to 4 decimals; allow one step for floating-point noise.
FLOAT_TOL = 1.5e-4


def analyse(name: str) -> dict[str, Any]:
    """The golden content of recording ``name``, computed by today's engine."""
    path, language = RECORDINGS[name]
    x, sr = read_wav(ROOT / path)
    runs = {}
    for run, settings in RUNS.items():
        result = analyze_samples(x, sr, **settings).to_json()
        shown = {k: sorted(v) if isinstance(v, frozenset) else v for k, v in settings.items()}
        runs[run] = {"settings": shown, "analyze": result}
    return {"source": path, "language": language, "runs": runs}


def dump(content: dict[str, Any]) -> str:
    """JSON with one frame per line, so that a regeneration shows a readable diff."""
    lines = ["{", f'  "source": {json.dumps(content["source"])},']
    lines.append(f'  "language": {json.dumps(content["language"])},')
    lines.append('  "runs": {')
    runs = list(content["runs"].items())
    for i, (run, body) in enumerate(runs):
        analyze = dict(body["analyze"])
        frames = analyze.pop("frames")
        lines.append(f"    {json.dumps(run)}: {{")
        lines.append(f'      "settings": {json.dumps(body["settings"])},')
        head = json.dumps(analyze)[:-1]  # the header object, left open for the frames
        lines.append(f'      "analyze": {head}, "frames": [')
        lines += [
            f"        {json.dumps(f)}{',' if j < len(frames) - 1 else ''}"
            for j, f in enumerate(frames)
        ]
        lines.append("      ]}")
        lines.append("    }" + ("," if i < len(runs) - 1 else ""))
    lines += ["  }", "}", ""]
    return "\n".join(lines)


def _differences(want: Any, got: Any, where: str) -> list[str]:
    if isinstance(want, dict) and isinstance(got, dict):
        if set(want) != set(got):
            return [f"{where}: fields {sorted(want)} != {sorted(got)}"]
        return [d for k in want for d in _differences(want[k], got[k], f"{where}.{k}")]
    if isinstance(want, list) and isinstance(got, list):
        if len(want) != len(got):
            return [f"{where}: {len(want)} items, now {len(got)}"]
        return [d for i, (a, b) in enumerate(zip(want, got, strict=True)) for d in
                _differences(a, b, f"{where}[{i}]")]  # fmt: skip
    both_float = isinstance(want, float) and isinstance(got, float)
    if both_float and math.isclose(want, got, rel_tol=0.0, abs_tol=FLOAT_TOL):
        return []
    return [] if want == got and type(want) is type(got) else [f"{where}: {want!r} -> {got!r}"]


def test_the_golden_recordings_cover_three_languages_and_two_rates() -> None:
    assert {lang for _, lang in RECORDINGS.values()} >= {"en", "cmn", "ja"}
    assert {p.stem for p in GOLDEN.glob("*.json")} == set(RECORDINGS)
    rates = {json.loads((GOLDEN / f"{n}.json").read_text())["runs"]["streaming"]["analyze"]
             ["sample_rate"] for n in RECORDINGS}  # fmt: skip
    assert {16000, 48000} <= rates


@pytest.mark.parametrize("name", sorted(RECORDINGS))
def test_the_engine_still_gives_the_golden_frames(name: str) -> None:
    want = json.loads((GOLDEN / f"{name}.json").read_text(encoding="utf-8"))
    got = analyse(name)
    diffs = _differences(want, json.loads(json.dumps(got)), name)
    assert not diffs, (
        f"{len(diffs)} differences from tests/core/golden/{name}.json (first 10):\n"
        + "\n".join(diffs[:10])
        + "\nIf the change is deliberate: python tests/core/test_golden_frames.py, and say"
        " why in the commit."
    )


#: A fresh process that loads the engine as ``lipstream serve`` does (the warm-up first,
#: with no SciPy module imported before it: the kernels import rocket-fft without
#: scipy.fft, and numba's own implementations load without scipy.linalg), then checks
#: the golden frames. In the test process SciPy is usually imported already (by other
#: test modules), so that path is not the one taken there.
AS_THE_SERVER = f"""
import json, sys
from lipstream.core import warm
warm.warm_up()
loaded = sorted(m for m in ("scipy.fft", "scipy.linalg") if m in sys.modules)
assert not loaded, loaded
sys.path[:0] = [{str(Path(__file__).parent)!r}, {str(Path(__file__).parents[1])!r}]
import test_golden_frames as g
for name in sorted(g.RECORDINGS):
    want = json.loads((g.GOLDEN / f"{{name}}.json").read_text(encoding="utf-8"))
    diffs = g._differences(want, json.loads(json.dumps(g.analyse(name))), name)
    assert not diffs, diffs[:10]
"""


def test_the_engine_loaded_as_the_server_loads_it_gives_the_golden_frames() -> None:
    r = subprocess.run(
        [sys.executable, "-c", AS_THE_SERVER],
        capture_output=True,
        text=True,
        timeout=deadline(300),
        check=False,
    )
    assert r.returncode == 0, r.stderr[-3000:]


def test_the_golden_files_are_written_as_dump_writes_them() -> None:
    """So that a regeneration's diff shows only what changed."""
    for name in RECORDINGS:
        text = (GOLDEN / f"{name}.json").read_text(encoding="utf-8")
        assert dump(json.loads(text)) == text, name


def main() -> int:
    GOLDEN.mkdir(exist_ok=True)
    for name in RECORDINGS:
        path = GOLDEN / f"{name}.json"
        path.write_text(dump(analyse(name)), encoding="utf-8")
        print(f"wrote {path.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
