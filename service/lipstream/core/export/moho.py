"""Moho / Papagayo switch data (``.dat``), as Rhubarb 1.14 writes it; OpenToonz reads it too.

Rhubarb's ``rhubarb/src/exporters/dat-exporter.cpp``::

    MohoSwitch1
    <frame> <shape>        one line per cue start, frame = 1 + floor(fps · start_s),
    ...                    a cue landing on the previous line's frame is skipped
    <frame> X              the end of the recording, closed (one frame later if it
                           would repeat the last frame)

Frames are 1-based.  ``preston_blair=True`` writes Rhubarb's ``--datUsePrestonBlair``
names (A→MBP, B→etc, C→E, D→AI, E→O, F→U, G→FV, H→L, X→rest; table in
``lipstream/data/sets_rhubarb.json``), the only names OpenToonz understands.

Departure: Rhubarb limits ``--datFrameRate`` to 24..100 because it resamples its
100 fps animation; ours is made at the stream's fps, so every allowed fps is written
as is (frame ``i`` of the analysis is Moho frame ``1 + i``).  Use a Moho project at
the analysis fps.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Final

from lipstream.core import sets
from lipstream.core.export.timeline import US_PER_S, Timeline, runs, timeline

HEADER: Final = "MohoSwitch1"
FIRST_FRAME: Final = 1
REST_SHAPE: Final = "X"


def write_moho(
    result: Mapping[str, Any], sound_file: str | None = None, *, preston_blair: bool = False
) -> str:
    """The switch data text (``\\n`` line ends, as Rhubarb writes)."""
    return moho(timeline(result), sound_file, preston_blair=preston_blair)


def moho(tl: Timeline, sound_file: str | None = None, *, preston_blair: bool = False) -> str:
    """:func:`write_moho` of a timeline."""
    names = sets.tables().preston_blair if preston_blair else None

    def name(shape: str) -> str:
        return names[shape] if names is not None else shape

    lines = [HEADER]
    last = 0  # Rhubarb's lastFrameNumber starts at 0, so frame 1 is always written
    for cue in runs(tl.shapes()):
        frame = FIRST_FRAME + cue.first
        if frame == last:
            continue
        lines.append(f"{frame} {name(cue.value)}")
        last = frame
    end = FIRST_FRAME + tl.duration_us * tl.fps // US_PER_S
    if end <= last:
        end = last + 1
    lines.append(f"{end} {name(REST_SHAPE)}")
    return "\n".join(lines) + "\n"
