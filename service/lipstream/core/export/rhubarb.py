"""Rhubarb Lip Sync 1.14 output formats: TSV, JSON and XML, byte for byte.

Read against Rhubarb's own source (``DanielSWolf/rhubarb-lip-sync``):

* ``rhubarb/src/exporters/tsv-exporter.cpp``: one ``start<TAB>shape`` line per cue
  (cues are runs of equal shapes, a ``JoiningContinuousTimeline``), then a last line
  with the end of the recording and the closed shape ``X``.
* ``json-exporter.cpp``: hand-written JSON, two-space indent, ``soundFile`` escaped by
  ``escapeJsonString`` (``tools/string-tools.cpp``: ``\\"``, ``\\\\``, ``\\b\\f\\n\\r\\t``,
  ``\\uXXXX`` (UTF-16) for controls and non-ASCII — what :func:`json.dumps` does), then
  ``duration`` and ``{ "start": s, "end": e, "value": "X" }`` cues.
* ``xml-exporter.cpp``: a Boost property tree written with ``xml_writer_settings(' ', 2)``
  (``<?xml version="1.0" encoding="utf-8"?>``, two-space indent, ``start``/``end``
  attributes, the shape as text).
* ``exporter-tools.cpp`` ``dummyShapeIfEmpty``: JSON and XML carry one zero-length
  ``X`` cue if there is no animation; TSV does not.
* ``tools/tools.cpp`` ``formatDuration``: seconds with two decimals.

Rhubarb's ``soundFile`` is the absolute path of the input; pass it as ``sound_file``
(``None`` writes an empty string).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any, Final
from xml.sax.saxutils import escape, quoteattr

from lipstream.core.export.timeline import CS_PER_S, Timeline, runs, timeline

#: The closed mouth Rhubarb writes at the end (``convertToTargetShapeSet(Shape::X, ...)``).
REST_SHAPE: Final = "X"
XML_HEADER: Final = '<?xml version="1.0" encoding="utf-8"?>'
#: Boost property_tree's text escapes (``encode_char_entities``).
XML_TEXT_ENTITIES: Final[Mapping[str, str]] = {'"': "&quot;", "'": "&apos;"}


def seconds(cs: int) -> str:
    """Centiseconds as Rhubarb prints them: ``"12.05"``."""
    return f"{cs // CS_PER_S}.{cs % CS_PER_S:02d}"


def cues(tl: Timeline) -> list[tuple[int, int, str]]:
    """(start cs, end cs, shape) of each run of equal shapes, covering 0 .. duration.

    Runs that would start at or after the truncated end are dropped (a frame that
    starts in the last centisecond of audio).
    """
    end = tl.duration_cs
    starts = [(tl.frame_cs(c.first), c.value) for c in runs(tl.shapes())]
    starts = [(s, v) for s, v in starts if s < end]
    merged: list[tuple[int, str]] = []
    for s, v in starts:
        if not merged or merged[-1][1] != v:
            merged.append((s, v))
    if not merged:
        return []
    bounds = [s for s, _ in merged[1:]] + [end]
    return [(s, e, v) for (s, v), e in zip(merged, bounds, strict=True)]


def _cues_or_dummy(tl: Timeline) -> list[tuple[int, int, str]]:
    return cues(tl) or [(0, 0, REST_SHAPE)]


def write_tsv(result: Mapping[str, Any], sound_file: str | None = None) -> str:
    """Rhubarb TSV: ``start\\tshape`` per cue, then ``end\\tX``."""
    return tsv(timeline(result), sound_file)


def tsv(tl: Timeline, sound_file: str | None = None) -> str:
    """:func:`write_tsv` of a timeline."""
    lines = [f"{seconds(s)}\t{v}" for s, _, v in cues(tl)]
    lines.append(f"{seconds(tl.duration_cs)}\t{REST_SHAPE}")
    return "\n".join(lines) + "\n"


def write_json(result: Mapping[str, Any], sound_file: str | None = None) -> str:
    """Rhubarb JSON: ``metadata`` (soundFile, duration) and ``mouthCues``."""
    return json_text(timeline(result), sound_file)


def json_text(tl: Timeline, sound_file: str | None = None) -> str:
    """:func:`write_json` of a timeline."""
    body = ",\n".join(
        f'    {{ "start": {seconds(s)}, "end": {seconds(e)}, "value": "{v}" }}'
        for s, e, v in _cues_or_dummy(tl)
    )
    return (
        "{\n"
        '  "metadata": {\n'
        f'    "soundFile": {json.dumps(sound_file or "")},\n'
        f'    "duration": {seconds(tl.duration_cs)}\n'
        "  },\n"
        '  "mouthCues": [\n'
        f"{body}\n"
        "  ]\n"
        "}\n"
    )


def _xml_text(tag: str, text: str, indent: str) -> str:
    if not text:
        return f"{indent}<{tag}/>"  # Boost writes an empty element this way
    return f"{indent}<{tag}>{escape(text, XML_TEXT_ENTITIES)}</{tag}>"


def write_xml(result: Mapping[str, Any], sound_file: str | None = None) -> str:
    """Rhubarb XML: ``<rhubarbResult>`` with ``<metadata>`` and ``<mouthCues>``."""
    return xml(timeline(result), sound_file)


def xml(tl: Timeline, sound_file: str | None = None) -> str:
    """:func:`write_xml` of a timeline."""
    lines = [
        XML_HEADER,
        "<rhubarbResult>",
        "  <metadata>",
        _xml_text("soundFile", sound_file or "", "    "),
        _xml_text("duration", seconds(tl.duration_cs), "    "),
        "  </metadata>",
        "  <mouthCues>",
    ]
    lines += [
        f"    <mouthCue start={quoteattr(seconds(s))} end={quoteattr(seconds(e))}>{v}</mouthCue>"
        for s, e, v in _cues_or_dummy(tl)
    ]
    lines += ["  </mouthCues>", "</rhubarbResult>"]
    return "\n".join(lines) + "\n"
