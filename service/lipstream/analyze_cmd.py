"""``lipstream analyze AUDIO.wav``: the file path of the engine, and a contract.

Writes the analyze JSON (see :meth:`AnalysisResult.to_json`), with the standard-set
fields of :mod:`lipstream.core.sets` in every frame, to stdout or ``-o``; or, with
``--format``, one of the exports of :mod:`lipstream.core.export` (the same
:func:`~lipstream.core.export.render` the HTTP endpoint uses).  ``--outputs`` picks
the frame fields of the ``json`` and ``csv`` formats.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from lipstream.core import sets
from lipstream.core.analyze import analyze_samples
from lipstream.core.errors import InvalidInput
from lipstream.core.export import DEFAULT_FORMAT, FORMATS, render
from lipstream.core.params import ALLOWED_FPS, DEFAULT_FPS, FILTERS, GENDERS
from lipstream.core.protocol import parse_tuning_value
from lipstream.wavfile import read_wav


def register(sub: Any) -> None:
    a = sub.add_parser("analyze", help="analyse a WAV file and write mouth states as JSON")
    a.add_argument("audio", help="WAV file (mono or stereo, PCM or float)")
    a.add_argument("-o", "--output", help="output file (default: stdout)")
    a.add_argument(
        "--fps", type=int, default=DEFAULT_FPS, help=f"frames per second, one of {ALLOWED_FPS}"
    )
    a.add_argument("--lookahead-ms", type=float, default=None, help="streaming look-ahead in ms")
    a.add_argument("--gender", default="auto", choices=GENDERS)
    mode = a.add_mutually_exclusive_group()
    mode.add_argument("--offline", action="store_true", help="our filter, unbounded look-ahead")
    mode.add_argument("--reference", action="store_true", help="the paper's filter as printed")
    # The spelling of `lipstream stream` and of /v1/analyze?filter=; --offline and
    # --reference stay (a contract). Exclusive with them, so they cannot disagree.
    mode.add_argument(
        "--filter",
        choices=FILTERS,
        default=None,
        help="streaming (default), offline (= --offline) or reference (= --reference)",
    )
    a.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="tuning parameter, e.g. --set tau1=0.02 --set smoothing=9 (repeatable)",
    )
    a.add_argument(
        "--format",
        default=DEFAULT_FORMAT,
        choices=FORMATS,
        help="output format: the analyze JSON, Rhubarb TSV/JSON/XML, Moho .dat, "
        "After Effects .jsx or CSV (default: %(default)s)",
    )
    a.add_argument(
        "--outputs",
        default=",".join(sets.OUTPUTS),
        metavar="NAME,...",
        help=f"frame fields of json and csv, from {','.join(sets.OUTPUTS)} (default: all)",
    )
    a.add_argument(
        "--preston-blair",
        action="store_true",
        help="moho only: Preston Blair shape names (MBP, etc, E, AI, O, U, FV, L, rest), "
        "as Rhubarb's --datUsePrestonBlair; OpenToonz needs them",
    )
    a.set_defaults(func=run)


def parse_setting(text: str) -> tuple[str, Any]:
    """``NAME=VALUE`` → (name, value); values parse as in ``/v1/analyze`` query parameters."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise InvalidInput(f"--set {text!r}: expected NAME=VALUE")
    return name, parse_tuning_value(value)


def run(args: argparse.Namespace) -> int:
    filt = (
        args.filter
        if args.filter is not None
        else "offline"
        if args.offline
        else "reference"
        if args.reference
        else "streaming"
    )
    try:
        tuning = dict(parse_setting(s) for s in args.set)
        outputs = sets.parse_outputs(args.outputs.split(","))
        samples, rate = read_wav(args.audio)
        result = analyze_samples(
            samples,
            rate,
            fps=args.fps,
            gender=args.gender,
            filter=filt,
            lookahead_ms=args.lookahead_ms,
            outputs=outputs,
            **tuning,
        )
        text, _ = render(
            result.to_json(),
            args.format,
            os.path.abspath(args.audio),  # Rhubarb's soundFile is the absolute path
            outputs=outputs,
            preston_blair=args.preston_blair,
        )
    except InvalidInput as exc:
        print(f"lipstream analyze: {exc}", file=sys.stderr)
        return 2
    if args.output:
        # newline="": the text's own line ends (CRLF in CSV) go to the file unchanged
        with open(args.output, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
    else:
        sys.stdout.write(text)
    return 0
