"""``lipstream analyze AUDIO.wav``: the command of the file path, and a contract.

Writes the analyze JSON (see :meth:`~lipstream.core.frames.AnalysisResult.to_json`), with
the standard-set fields of :mod:`lipstream.core.sets` in every frame, to stdout or
``-o``; or, with ``--format``, one of the exports of :mod:`lipstream.core.export` (the
same :func:`~lipstream.core.export.render` the HTTP endpoint uses).  ``--outputs`` picks
the frame fields of the ``json`` and ``csv`` formats.

The file path itself, shared with ``POST /v1/analyze``, is :mod:`lipstream.files`; it is
imported when the command runs, so that building the parser of every command (``lipstream
stream``, ``subscribe``, ... take their options and texts from here) loads no engine.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from typing import Any, Final

from lipstream.core import sets
from lipstream.core.errors import InvalidInput
from lipstream.core.export import DEFAULT_FORMAT, FORMATS
from lipstream.core.params import (
    ALLOWED_FPS,
    DEFAULT_FPS,
    DEFAULT_LOOKAHEAD_MS,
    FILTERS,
    GENDERS,
    TOP_LEVEL_PARAMS,
    TUNING_PARAMS,
)
from lipstream.core.settings import StreamSettings, parse_tuning_value

#: ``--filter``, for ``analyze`` and ``stream``.
FILTER_HELP = (
    "how lip height becomes key images: streaming (default; the server's filter: causal, "
    "fixed look-ahead), offline (the same filter seeing the whole file), reference (the "
    "paper's filter, section 3.2, as printed), eq2 (the "
    "paper's baseline, its Eq. 2: fixed thresholds 1/3 and 2/3 on the lip height, no "
    "peaks or holds; for comparison only)"
)

#: What the frame fields mean when they seem to disagree (``analyze``, ``stream``,
#: ``subscribe``; PROTOCOL.md says the same).
FIELDS_EPILOG = (
    "Frame fields: key is the drawing to show (0 closed, 1 partly open, 2 open), decided "
    "by the key filter over several frames (by default by level: closed on pauses and on "
    "closures heard in the audio, open from the open level, partly open otherwise, "
    "one-frame changes held; the paper's per-peak filter with --set keys=peaks). So key "
    "can be 0 while lip_height reads 0.7 (a closure heard, a drawing held). lip_height is "
    "the continuous mouth opening (0..1) at that frame, the smoothed measure the key "
    "filter starts from. viseme is the lip-shape class (spread, rounded, ...) from the "
    "formants: a shape, not an opening; closed or silent where the mouth is closed at "
    "the noise floor, never closed or silent while key is 2. Drive three drawings from "
    "key, a jaw or blendshape from lip_height, the mouth shape from viseme."
)


def register(sub: Any) -> None:
    a = sub.add_parser(
        "analyze",
        help="analyse a WAV file and write mouth states as JSON",
        description="Analyse a WAV file and write its mouth states (the analyze JSON, "
        "or an export format with --format).",
        epilog=FIELDS_EPILOG,
    )
    a.add_argument("audio", help="WAV file (mono or stereo, PCM or float)")
    a.add_argument("-o", "--output", help="output file (default: stdout)")
    add_settings_options(
        a,
        set_help="tuning parameter, e.g. --set tau1=0.02 --set smoothing=9 (repeatable)",
        outputs_help="frame fields of json and csv",
    )
    a.add_argument(
        "--format",
        default=DEFAULT_FORMAT,
        choices=FORMATS,
        help="output format: the analyze JSON, Rhubarb TSV/JSON/XML, Moho .dat, "
        "After Effects .jsx or CSV (default: %(default)s)",
    )
    a.add_argument(
        "--preston-blair",
        action="store_true",
        help="moho only: Preston Blair shape names (MBP, etc, E, AI, O, U, FV, L, rest), "
        "as Rhubarb's --datUsePrestonBlair; OpenToonz needs them",
    )
    a.set_defaults(func=run)


#: The settings that are options of their own, not tuning (``--set fps=30`` names these).
OWN_OPTIONS: Final[Mapping[str, str]] = {
    "fps": "--fps",
    "gender": "--gender",
    "filter": "--filter",
    "lookahead_ms": "--lookahead-ms",
}
assert set(OWN_OPTIONS) | {"sample_rate"} == set(TOP_LEVEL_PARAMS), "an option per setting"


def parse_setting(text: str) -> tuple[str, Any]:
    """``NAME=VALUE`` → (name, value); values parse as in ``/v1/analyze`` query parameters.

    The name must be a tuning name (:data:`~lipstream.core.params.TUNING_PARAMS`); a
    setting with an option of its own is refused with that option named."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise InvalidInput(f"--set {text!r}: expected NAME=VALUE")
    if name in OWN_OPTIONS:
        raise InvalidInput(
            f"--set {text!r}: {name} is not a tuning setting; use {OWN_OPTIONS[name]} {value}"
        )
    if name == "sample_rate":
        raise InvalidInput(
            f"--set {text!r}: sample_rate is not a tuning setting; it is the WAV file's own"
        )
    if name not in TUNING_PARAMS:
        raise InvalidInput(
            f"--set {text!r}: unknown tuning setting {name!r}; known: {list(TUNING_PARAMS)}"
        )
    return name, parse_tuning_value(value)


def add_settings_options(p: argparse.ArgumentParser, *, set_help: str, outputs_help: str) -> None:
    """The options of :class:`~lipstream.core.settings.StreamSettings`, one per field
    (``--fps``, ``--gender``, ``--filter`` with its aliases ``--offline`` and
    ``--reference``, ``--lookahead-ms``, ``--outputs``, ``--set NAME=VALUE`` for the
    tuning), for ``lipstream analyze`` and ``lipstream stream``; read back by
    :func:`settings_from_args`."""
    p.add_argument(
        "--fps",
        type=int,
        default=DEFAULT_FPS,
        help=f"frames per second, one of {ALLOWED_FPS} (default {DEFAULT_FPS})",
    )
    p.add_argument(
        "--lookahead-ms",
        type=float,
        default=None,
        help="look-ahead of the streaming filter in ms "
        f"(default {DEFAULT_LOOKAHEAD_MS:g}: one frame at 24 fps)",
    )
    p.add_argument(
        "--gender",
        default="auto",
        choices=GENDERS,
        help="speaker's formant range: auto (from pitch, default), male or female",
    )
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--offline", action="store_true", help="= --filter offline")
    mode.add_argument("--reference", action="store_true", help="= --filter reference")
    # The spelling of /v1/analyze?filter= and start.filter; --offline and --reference
    # stay (a contract). Exclusive with them, so they cannot disagree.
    mode.add_argument("--filter", choices=FILTERS, default=None, help=FILTER_HELP)
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help=set_help)
    p.add_argument(
        "--outputs",
        default=",".join(sets.OUTPUTS),
        metavar="NAME,...",
        help=f"{outputs_help}, from {','.join(sets.OUTPUTS)} (default: all)",
    )


def settings_from_args(args: argparse.Namespace) -> StreamSettings:
    """The settings that :func:`add_settings_options`' options name; InvalidInput for a
    bad ``--set`` or ``--outputs`` (the values are checked where the engine runs)."""
    filt = (
        args.filter
        if args.filter is not None
        else "offline"
        if args.offline
        else "reference"
        if args.reference
        else "streaming"
    )
    return StreamSettings(
        fps=args.fps,
        gender=args.gender,
        filter=filt,
        lookahead_ms=args.lookahead_ms,
        outputs=tuple(o.strip() for o in args.outputs.split(",") if o.strip()),
        tuning=dict(parse_setting(s) for s in args.set),
    )


def run(args: argparse.Namespace) -> int:
    from lipstream.files import analysis_chunks

    try:
        data = analysis_chunks(
            args.audio,
            settings_from_args(args),
            format=args.format,
            preston_blair=args.preston_blair,
        )
    except InvalidInput as exc:
        print(f"lipstream analyze: {exc}", file=sys.stderr)
        return 2
    # bytes, a piece at a time: the text's own line ends (CRLF in CSV) go out unchanged
    from lipstream.output import write_output

    return write_output(args.output, data, "analyze")
