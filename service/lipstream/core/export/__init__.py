"""Exports of the ``lipstream analyze`` JSON to animation tools: pure, dict in → text out.

:func:`render` is the one entry point, shared by ``lipstream analyze --format`` and
``POST /v1/analyze?format=``; both therefore give the same bytes.

=============== ====================== ============================================
format          media type             what
=============== ====================== ============================================
``json``        application/json       the analyze JSON (with the :mod:`sets` fields)
``rhubarb-tsv`` text/tab-separated-... Rhubarb Lip Sync 1.14 TSV (:mod:`.rhubarb`)
``rhubarb-json`` application/json      Rhubarb JSON
``rhubarb-xml`` application/xml        Rhubarb XML
``moho``        text/plain             Moho/Papagayo switch data ``.dat`` (:mod:`.moho`)
``aejsx``       text/javascript        After Effects ExtendScript (:mod:`.aejsx`)
``csv``         text/csv               one row per frame, every field (:mod:`.table`)
=============== ====================== ============================================

All text is UTF-8.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any, Final

from lipstream.core import sets
from lipstream.core.errors import InvalidInput
from lipstream.core.export import aejsx, moho, rhubarb, table
from lipstream.core.export.timeline import Timeline, timeline

Writer = Callable[[Mapping[str, Any], "str | None"], str]

FORMATS: Final[tuple[str, ...]] = (
    "json",
    "rhubarb-tsv",
    "rhubarb-json",
    "rhubarb-xml",
    "moho",
    "aejsx",
    "csv",
)
DEFAULT_FORMAT: Final = "json"
MEDIA_TYPES: Final[Mapping[str, str]] = {
    "json": "application/json",
    "rhubarb-tsv": "text/tab-separated-values",
    "rhubarb-json": "application/json",
    "rhubarb-xml": "application/xml",
    "moho": "text/plain",
    "aejsx": "text/javascript",
    "csv": "text/csv",
}
#: File name extensions (e.g. for a Content-Disposition header).
EXTENSIONS: Final[Mapping[str, str]] = {
    "json": "json",
    "rhubarb-tsv": "tsv",
    "rhubarb-json": "json",
    "rhubarb-xml": "xml",
    "moho": "dat",
    "aejsx": "jsx",
    "csv": "csv",
}
#: Formats whose content follows ``outputs``; the others have a fixed content.
TABULAR: Final[frozenset[str]] = frozenset({"json", "csv"})
#: The frame fields the other formats read (:mod:`.timeline`): all they are given.
TIMELINE_OUTPUTS: Final[frozenset[str]] = frozenset({"key", "rhubarb"})

_WRITERS: Final[Mapping[str, Writer]] = {
    "json": table.write_json,
    "rhubarb-tsv": rhubarb.write_tsv,
    "rhubarb-json": rhubarb.write_json,
    "rhubarb-xml": rhubarb.write_xml,
    "moho": moho.write_moho,
    "aejsx": aejsx.write_aejsx,
    "csv": table.write_csv,
}

#: The cue formats' writers, from a timeline (``moho`` takes preston_blair too).
_TIMELINE_WRITERS: Final[Mapping[str, Callable[[Timeline, str | None], str]]] = {
    "rhubarb-tsv": rhubarb.tsv,
    "rhubarb-json": rhubarb.json_text,
    "rhubarb-xml": rhubarb.xml,
    "moho": moho.moho,
    "aejsx": aejsx.aejsx,
}


def check_format(fmt: str) -> str:
    """``fmt`` if it is one of :data:`FORMATS`, else InvalidInput naming it."""
    if fmt not in _WRITERS:
        raise InvalidInput(f"format={str(fmt)[:40]!r} not in {FORMATS}")
    return fmt


def enrich(result: Mapping[str, Any], outputs: Iterable[str] = sets.OUTPUTS) -> dict[str, Any]:
    """The analyze JSON with the :func:`sets.frame_fields` of ``outputs`` in every frame.

    Each frame keeps ``frame``, ``time``, ``sample`` and whatever else it has, except
    that ``key``, ``lip_height`` and ``viseme`` are kept only if in ``outputs``; the
    set fields the frame lacks are derived from its ``viseme`` (``None`` if absent),
    ``key``, ``lip_height`` and ``mouth_form`` (the heard form; absent or ``None``: the
    class's); fields it has are kept (a null ``mouth_form`` is derived), so enriching
    twice changes nothing.  The input is
    not modified.
    """
    chosen = sets.parse_outputs(outputs)
    dropped = frozenset(sets.OUTPUTS) - chosen
    frames = []
    for f in result.get("frames", []):
        if "key" not in f or "lip_height" not in f:
            raise InvalidInput(f"frame {f.get('frame')!r} has no key or lip_height to derive from")
        # Fields the engine already computed stay as they are (it derived them from
        # its own viseme label, which may not be in the frame); missing ones are
        # derived here from what the frame has.
        # (a null mouth_form is no heard form: derived, the class's, like a missing one)
        missing = frozenset(
            o
            for o in chosen - sets.FRAME_OUTPUTS
            if o not in f or (o == "mouth_form" and f[o] is None)
        )
        d = dict(f)
        if missing:
            d.update(
                sets.frame_fields(
                    f.get("viseme"), f["key"], f["lip_height"], missing, f.get("mouth_form")
                )
            )
        d = {k: v for k, v in d.items() if k not in dropped}
        frames.append(d)
    out = dict(result)
    out["frames"] = frames
    return out


def render(
    result_json: Mapping[str, Any],
    fmt: str,
    sound_file: str | None,
    *,
    outputs: Iterable[str] = sets.OUTPUTS,
    preston_blair: bool = False,
) -> tuple[str, str]:
    """The analyze JSON (as :meth:`AnalysisResult.to_json` gives it) in format ``fmt``.

    Args:
        result_json: the analyze JSON, plain (standard-set fields are added here).
        fmt: one of :data:`FORMATS`.
        sound_file: the audio's path as Rhubarb's ``soundFile`` metadata (Rhubarb writes
            the absolute path) and in the ExtendScript's message; ``None``: empty.
        outputs: fields of the ``json`` and ``csv`` formats (default: all of
            :data:`sets.OUTPUTS`); the other formats need no choice.
        preston_blair: ``moho`` only: Preston Blair shape names (for OpenToonz).

    Returns:
        (text, media type); the text ends with a newline.

    Raises:
        InvalidInput: unknown format or output, ``preston_blair`` with another format,
        or a malformed ``result_json``.
    """
    check_format(fmt)
    chosen = sets.parse_outputs(outputs)
    _check_preston_blair(fmt, preston_blair)
    if fmt not in TABULAR:
        data = enrich(result_json, TIMELINE_OUTPUTS)
        return render_timeline(timeline(data), fmt, sound_file, preston_blair=preston_blair)
    return _WRITERS[fmt](enrich(result_json, chosen), sound_file), MEDIA_TYPES[fmt]


def _check_preston_blair(fmt: str, preston_blair: bool) -> None:
    if preston_blair and fmt != "moho":
        raise InvalidInput(f"preston_blair applies to format 'moho' only, not {fmt!r}")


def render_timeline(
    tl: Timeline, fmt: str, sound_file: str | None, *, preston_blair: bool = False
) -> tuple[str, str]:
    """A cue format (one of :data:`FORMATS` not :data:`TABULAR`) of a :class:`Timeline`:
    what :func:`render` gives for the analyze JSON the timeline comes from.

    Raises:
        InvalidInput: unknown or tabular format, ``preston_blair`` with another format.
    """
    check_format(fmt)
    if fmt in TABULAR:
        raise InvalidInput(f"format {fmt!r} is made from frames, not from a timeline")
    _check_preston_blair(fmt, preston_blair)
    if fmt == "moho":
        text = moho.moho(tl, sound_file, preston_blair=preston_blair)
    else:
        text = _TIMELINE_WRITERS[fmt](tl, sound_file)
    return text, MEDIA_TYPES[fmt]


__all__ = [
    "DEFAULT_FORMAT",
    "EXTENSIONS",
    "FORMATS",
    "MEDIA_TYPES",
    "Timeline",
    "check_format",
    "enrich",
    "render",
    "render_timeline",
]
