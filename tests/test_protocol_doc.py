"""PROTOCOL.md and docs/SETTINGS.md say what the code does: the filters the
server takes, what ``started`` sends (its example and the list of additions to version 1),
every field of the analyze JSON and what ``latency_ms`` is for each filter, and what
``server.http_timeout_s`` covers."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lipstream.core.analyze import analyze_samples
from lipstream.core.params import FILTERS
from lipstream.core.protocol import DEFAULT_LIMITS, PublishProtocol, Started

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = (ROOT / "PROTOCOL.md").read_text(encoding="utf-8")
SETTINGS = (ROOT / "docs" / "SETTINGS.md").read_text(encoding="utf-8")


def section(title: str, text: str = PROTOCOL) -> str:
    """The text of the section whose heading ends with ``title``, up to the next heading
    of the same or a higher level."""
    m = re.search(rf"^(#+) [^\n]*{re.escape(title)}\n", text, re.M)
    assert m, f"no section {title!r}"
    rest = text[m.end() :]
    nxt = re.search(rf"^#{{1,{len(m.group(1))}}} ", rest, re.M)
    return rest[: nxt.start()] if nxt else rest


def table(text: str) -> dict[str, str]:
    """``| `name` | ... |`` rows of a Markdown table → {name: the whole row}."""
    return {m[1]: m[0] for m in re.finditer(r"^\| `([\w.]+)` \|.*$", text, re.M)}


def started(filter: str = "streaming") -> dict[str, Any]:
    proto = PublishProtocol("s1", DEFAULT_LIMITS, room="stage-1")
    start = {"type": "start", "v": 1, "sample_rate": 16000, "filter": filter}
    (msg,) = proto.receive(json.dumps(start))
    assert isinstance(msg, Started), msg
    return msg.to_dict()


def test_every_filter_is_in_every_filter_list() -> None:
    start_row = table(section("`start` (client → server, JSON)"))["filter"]
    query = re.search(r"`filter` \(([^)]*)\)", section("HTTP: `POST /v1/analyze`"))
    assert query, "no filter list in §HTTP"
    for name in FILTERS:
        assert f'`"{name}"`' in start_row, (name, start_row)
        assert f"`{name}`" in query.group(1), (name, query.group(0))


def test_the_started_example_has_every_field_the_server_sends() -> None:
    text = section("`started` (server → client, JSON)")
    example = json.loads(re.search(r"```json\n(.*?)```", text, re.S).group(1))  # type: ignore[union-attr]
    sent = started()
    assert set(sent) <= set(example), sorted(set(sent) - set(example))
    # Each field beyond the settings echoed back is explained in a bullet.
    for name in ("session", "latency_ms", "latency_samples", "room", "lookahead_frames", "tuning"):
        assert f"`{name}`" in text, name


def test_the_additions_to_version_1_list_started_lookahead_frames_and_eq2() -> None:
    additions = re.search(r"Additions to version 1 so far:(.*?)(?:\n\n|$)", PROTOCOL, re.S)
    assert additions, "no list of additions to version 1"
    for item in ("`started.lookahead_frames`", "`started.worker`", "`started.tuning`", "`eq2`"):
        assert item in additions.group(1), item


@pytest.mark.parametrize("filter", FILTERS)
def test_every_field_of_the_analyze_json_is_documented(filter: str) -> None:
    x = (np.random.default_rng(0).standard_normal(8000) * 3000).astype(np.int16)
    doc = analyze_samples(x, 16000, filter=filter).to_json()
    rows = table(section("The analyze JSON"))
    assert list(rows) == list(doc), (list(rows), list(doc))
    # The README's example names them all too.
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    example = re.search(r'`\{"version": 1, .*?\}`', readme)
    assert example, "no analyze JSON example in the README"
    for name in doc:
        assert f'"{name}"' in example.group(0), name


@pytest.mark.parametrize("filter", FILTERS)
def test_latency_ms_is_what_the_doc_says_for_each_filter(filter: str) -> None:
    """The streaming filter's latency is the live session's; the whole-file filters'
    is the file's length (frame 0 waits for all of it): the doc says which."""
    x = (np.random.default_rng(0).standard_normal(12345) * 3000).astype(np.int16)
    doc = analyze_samples(x, 16000, filter=filter).to_json()
    live = started(filter)
    row = table(section("The analyze JSON"))["latency_ms"]
    if filter == "streaming":
        assert doc["latency_ms"] == round(live["latency_ms"], 3)
        assert doc["lookahead_frames"] == live["lookahead_frames"]
    else:
        assert live["latency_ms"] is None and "lookahead_frames" not in live
        assert doc["latency_ms"] == round(1000 * 12345 / 16000, 3)
        assert doc["latency_ms"] == pytest.approx(1000 * doc["duration_s"], abs=1e-3)
        assert doc["lookahead_frames"] is None
        assert f"`{filter}`" in row and "the file's length" in row, row


def test_settings_and_protocol_agree_on_what_http_timeout_s_covers() -> None:
    """PROTOCOL.md §HTTP: the analysis and its response end at http_timeout_s after the
    connection opened; SETTINGS.md must say the same, not "the handshake and the body"."""
    http = section("HTTP: `POST /v1/analyze`")
    assert "`http_timeout_s`" in http and "the response" in http
    row = next(
        line for line in SETTINGS.splitlines() if line.startswith("| `server.http_timeout_s`")
    )
    for covered in ("handshake", "body", "analysis", "response", "503 `timeout`"):
        assert covered in row, (covered, row)
