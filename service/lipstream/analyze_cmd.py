"""``lipstream analyze AUDIO.wav``: the file path of the engine, and a contract.

Writes the analyze JSON (see :meth:`AnalysisResult.to_json`), with the standard-set
fields of :mod:`lipstream.core.sets` in every frame, to stdout or ``-o``; or, with
``--format``, one of the exports of :mod:`lipstream.core.export` (the same
:func:`~lipstream.core.export.render` the HTTP endpoint uses).  ``--outputs`` picks
the frame fields of the ``json`` and ``csv`` formats.

:class:`FileAnalysis` is the file path itself, shared with ``POST /v1/analyze``: the
WAV is read in blocks (:class:`~lipstream.wavfile.WavReader`) and pushed through one
engine :class:`~lipstream.core.session.Session` block by block, so memory does not grow
with the file beyond the frames themselves (with ``filter=offline``/``reference`` the
engine also holds the utterance's per-10-ms features until the end, by design). The
engine's output does not depend on how the audio is split, so this gives exactly the
frames of analysing the whole signal at once. A file whose sample rate the engine does
not take is resampled (:class:`~lipstream.wavfile.Resampler`, ``resample_poly``'s
filter, block by block) to the nearest rate it does; the JSON's ``sample_rate`` and
every ``sample`` are then at that rate.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import sys
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, Final

from lipstream.core import sets
from lipstream.core.analyze import AnalysisResult
from lipstream.core.errors import InvalidInput
from lipstream.core.export import (
    DEFAULT_FORMAT,
    FORMATS,
    MEDIA_TYPES,
    TABULAR,
    check_format,
    enrich,
    render,
    render_timeline,
)
from lipstream.core.export.table import csv_body, csv_columns, csv_header, flatten
from lipstream.core.export.timeline import frames_inside, timeline
from lipstream.core.frames import Frame, FrameTrack
from lipstream.core.params import (
    ALLOWED_FPS,
    ALLOWED_RATES,
    DEFAULT_FPS,
    DEFAULT_LOOKAHEAD_MS,
    FILTERS,
    GENDERS,
    TOP_LEVEL_PARAMS,
    TUNING_PARAMS,
)
from lipstream.core.protocol import parse_tuning_value
from lipstream.core.session import Session, SessionConfig
from lipstream.wavfile import Resampler, WavReader, nearest_rate, read_blocks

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
    a.add_argument(
        "--fps",
        type=int,
        default=DEFAULT_FPS,
        help=f"frames per second, one of {ALLOWED_FPS} (default {DEFAULT_FPS})",
    )
    a.add_argument(
        "--lookahead-ms",
        type=float,
        default=None,
        help="look-ahead of the streaming filter in ms "
        f"(default {DEFAULT_LOOKAHEAD_MS:g}: one frame at 24 fps)",
    )
    a.add_argument(
        "--gender",
        default="auto",
        choices=GENDERS,
        help="speaker's formant range: auto (from pitch, default), male or female",
    )
    mode = a.add_mutually_exclusive_group()
    mode.add_argument("--offline", action="store_true", help="= --filter offline")
    mode.add_argument("--reference", action="store_true", help="= --filter reference")
    # The spelling of `lipstream stream` and of /v1/analyze?filter=; --offline and
    # --reference stay (a contract). Exclusive with them, so they cannot disagree.
    mode.add_argument(
        "--filter",
        choices=FILTERS,
        default=None,
        help=FILTER_HELP,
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


#: Frames enriched and encoded at a time when the analyze JSON or the CSV is written.
JSON_CHUNK = 256


def _frame_dicts(frames: Sequence[Frame], start: int, stop: int) -> list[dict[str, Any]]:
    """``to_dict()`` of ``frames[start:stop]`` (a FrameTrack makes no Frame list)."""
    if isinstance(frames, FrameTrack):
        return frames.dicts(start, stop)
    return [f.to_dict() for f in frames[start:stop]]


#: The fields of a frame that sets.frame_fields makes.
_SET_FIELDS: frozenset[str] = frozenset(sets.OUTPUTS) - sets.FRAME_OUTPUTS


class FileAnalysis:
    """A WAV file, fed in blocks of any size, → the engine's frames → one export.

    ``push(block)`` for each block of the file, then ``finish()`` → the result, then
    ``chunks(result)`` → the bytes of ``format`` in pieces (or ``render(result)``, the
    bytes whole). The settings are checked on construction (InvalidInput naming the
    value), before any audio is read; audio problems raise
    :class:`~lipstream.wavfile.BadAudio`.

    Memory: frames are kept in a :class:`~lipstream.core.frames.FrameTrack` (42 bytes
    a frame) with the fields the engine decides (key, lip height and, if any
    standard-set field is wanted, the viseme class and mouth form); the set fields (oculus, arkit,
    ...) are derived from those when the output is written (the very function the
    engine would call, so the bytes are the same). The analyze JSON and the CSV are
    written :data:`JSON_CHUNK` frames at a time, so no copy of all the frames as
    objects or text exists; the formats made of cues (Rhubarb's, Moho's, the After
    Effects script) are built whole from the key and the Rhubarb shape of each frame
    (a small dict a frame while they are written; their text is a few bytes a cue).
    """

    def __init__(
        self,
        name: str,
        *,
        fps: int = DEFAULT_FPS,
        gender: str = "auto",
        filter: str = "streaming",
        lookahead_ms: float | None = None,
        outputs: frozenset[str] = sets.DEFAULT_OUTPUTS,
        tuning: Mapping[str, Any] | None = None,
        format: str = DEFAULT_FORMAT,
    ) -> None:
        self.name = name
        self.format = check_format(format)
        self.outputs = sets.parse_outputs(outputs)
        wanted = self.outputs if format in TABULAR else frozenset(sets.OUTPUTS)
        # key and lip height, and what the other sets are made from: the class and the form
        kept = sets.FRAME_OUTPUTS | (
            {"viseme", "mouth_form"} if wanted - sets.FRAME_OUTPUTS else set()
        )
        self._settings: dict[str, Any] = {
            "fps": fps,
            "gender": gender,
            "filter": filter,
            "lookahead_ms": lookahead_ms,
            "tuning": dict(tuning or {}),
            "outputs": frozenset(kept),
        }
        self._config(16000)  # every setting but the rate, checked before the audio
        self.reader = WavReader(name)
        self.session: Session | None = None
        #: set when the file's rate is not one of the engine's (then resampled)
        self.resampler: Resampler | None = None
        #: samples given to the engine (at the analysed rate)
        self.analysed = 0
        self.frames = FrameTrack(sets.VISEMES)

    @property
    def media_type(self) -> str:
        return MEDIA_TYPES[self.format]

    def _config(self, rate: int) -> SessionConfig:
        return SessionConfig(sample_rate=rate, encoding="f32le", **self._settings)

    @property
    def samples(self) -> int:
        """Samples read so far (at the file's rate)."""
        return self.reader.samples_out

    def push(self, block: bytes | bytearray | memoryview) -> None:
        x = self.reader.push(block)
        if self.session is None:
            rate = self.reader.sample_rate
            if rate is None:
                return
            if rate not in ALLOWED_RATES:
                # A file at any rate is analysed at the nearest one the engine takes.
                self.resampler = Resampler(rate, nearest_rate(rate))
                rate = nearest_rate(rate)
            self.session = Session(self._config(rate))
        if self.resampler is not None:
            x = self.resampler.push(x)
        if x.size:
            self.analysed += x.size
            self.frames.extend(self.session.push(x))

    def finish(self) -> AnalysisResult:
        self.reader.finish()
        s = self.session
        assert s is not None, "finish() succeeded, so the header was read"
        if self.resampler is not None:
            tail = self.resampler.flush()
            self.analysed += tail.size
            self.frames.extend(s.push(tail))
        self.frames.extend(s.flush())
        frames, self.frames = self.frames, FrameTrack(sets.VISEMES)
        return AnalysisResult(frames, s.config.params, s.latency_ms, self.analysed)

    def chunks(
        self, result: AnalysisResult, sound_file: str | None = None, preston_blair: bool = False
    ) -> Iterator[bytes]:
        """The bytes of :func:`export.render` for ``result``, in pieces (settings errors,
        InvalidInput, come with the first piece)."""
        if preston_blair and self.format != "moho":
            render({"frames": []}, self.format, None, preston_blair=True)  # its error
        doc = dataclasses.replace(result, frames=[]).to_json()
        assert list(doc)[-1] == "frames", "frames is the last key of the analyze JSON"
        frames = result.frames
        if self.format == "json":
            yield from self._json_chunks(doc, frames)
        elif self.format == "csv":
            yield from self._csv_chunks(frames)
        else:
            # The cue formats read only each frame's key and Rhubarb shape: a byte each.
            tl = timeline(doc)  # fps and duration, checked as render checks them
            n = frames_inside(len(frames), tl.fps, tl.duration_us)
            shapes, keys = [], bytearray()
            for i in range(0, n, JSON_CHUNK):
                chunk = _frame_dicts(frames, i, min(n, i + JSON_CHUNK))
                # what enrich adds as "rhubarb" (sets.frame_fields), and frame_shape reads
                shapes.append(
                    "".join(
                        sets.rhubarb_shape(
                            d.get("viseme"), d["key"], d["lip_height"], d.get("mouth_form")
                        )
                        for d in chunk
                    )
                )
                keys.extend(d["key"] for d in chunk)
            tl = dataclasses.replace(tl, given_shapes="".join(shapes), given_keys=bytes(keys))
            text, _ = render_timeline(tl, self.format, sound_file, preston_blair=preston_blair)
            yield text.encode("utf-8")

    def _enriched(self, frames: Sequence[Frame]) -> Iterator[list[dict[str, Any]]]:
        """The frames with their set fields (as render adds them), JSON_CHUNK at a time."""
        dropped = frozenset(sets.OUTPUTS) - self.outputs
        for i in range(0, len(frames), JSON_CHUNK):
            chunk = _frame_dicts(frames, i, i + JSON_CHUNK)
            if not isinstance(frames, FrameTrack):
                yield enrich({"frames": chunk}, self.outputs)["frames"]
                continue
            # enrich(), with the set fields of the chunk's frames computed at once, as
            # the engine computes them (frame_fields_many: frame_fields' values, bit for
            # bit); a FrameTrack's frames all have the same fields.
            wanted = self.outputs - sets.FRAME_OUTPUTS
            if wanted - chunk[0].keys():
                # every set field made again, in the order the engine writes them (the
                # class and the form kept are what it made them from: the same values)
                items = [
                    (d.get("viseme"), d["key"], d["lip_height"], d.get("mouth_form")) for d in chunk
                ]
                made = sets.frame_fields_many(items, wanted)
                for i, (d, fields) in enumerate(zip(chunk, made, strict=True)):
                    base = {k: v for k, v in d.items() if k not in _SET_FIELDS}
                    base.update(fields)
                    chunk[i] = base
            yield [{k: v for k, v in d.items() if k not in dropped} for d in chunk]

    def _json_chunks(self, doc: dict[str, Any], frames: Sequence[Frame]) -> Iterator[bytes]:
        # table.write_json is json.dumps(doc, separators=(",", ":")) + "\n", and "frames"
        # is the document's last key: the same bytes, a chunk of frames at a time.
        del doc["frames"]
        dumps = json.JSONEncoder(separators=(",", ":")).encode
        yield dumps(doc)[:-1].encode() + b',"frames":['
        sep = b""
        for chunk in self._enriched(frames):
            yield sep + ",".join(map(dumps, chunk)).encode()
            sep = b","
        yield b"]}\n"

    def _csv_chunks(self, frames: Sequence[Frame]) -> Iterator[bytes]:
        # table.write_csv: a header of every field in order of first appearance, then a
        # row per frame. The engine's frames all have the same fields, so the first
        # chunk names them all (checked on every chunk).
        columns: list[str] | None = None
        for chunk in self._enriched(frames):
            rows = [flatten(f) for f in chunk]
            if columns is None:
                columns = csv_columns(rows)
                yield csv_header(columns).encode()
            elif not set(csv_columns(rows)) <= set(columns):
                raise AssertionError(f"frames {rows[0].get('frame')}..: new CSV columns")
            yield csv_body(rows, columns).encode()
        if columns is None:
            yield csv_header(csv_columns([])).encode()

    def render(
        self, result: AnalysisResult, sound_file: str | None = None, preston_blair: bool = False
    ) -> tuple[bytes, str]:
        """(the export's bytes, its media type): what :func:`export.render` gives."""
        return b"".join(self.chunks(result, sound_file, preston_blair)), self.media_type


def analysis_chunks(path: str, *, preston_blair: bool = False, **settings: Any) -> Iterator[bytes]:
    """The export of the WAV file at ``path`` in pieces (settings: :class:`FileAnalysis`'s).

    The file is analysed, and the first piece made (so settings errors raise), before
    this returns."""
    fa = FileAnalysis(path, **settings)
    for block in read_blocks(path):
        fa.push(block)
    # Rhubarb's soundFile is the absolute path
    chunks = fa.chunks(fa.finish(), os.path.abspath(path), preston_blair)
    first = next(chunks)
    return itertools.chain([first], chunks)


def analyze_file(path: str, *, preston_blair: bool = False, **settings: Any) -> bytes:
    """The export of the WAV file at ``path``, whole (settings: :class:`FileAnalysis`'s)."""
    return b"".join(analysis_chunks(path, preston_blair=preston_blair, **settings))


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
        data = analysis_chunks(
            args.audio,
            fps=args.fps,
            gender=args.gender,
            filter=filt,
            lookahead_ms=args.lookahead_ms,
            outputs=outputs,
            tuning=tuning,
            format=args.format,
            preston_blair=args.preston_blair,
        )
    except InvalidInput as exc:
        print(f"lipstream analyze: {exc}", file=sys.stderr)
        return 2
    # bytes, a piece at a time: the text's own line ends (CRLF in CSV) go out unchanged
    from lipstream.output import write_output

    return write_output(args.output, data, "analyze")
