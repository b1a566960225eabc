"""The file path of the engine: a WAV file, in blocks, → one engine session → an export.

:class:`FileAnalysis` is the path ``lipstream analyze`` (:mod:`lipstream.analyze_cmd`) and
``POST /v1/analyze`` (:mod:`lipstream.server.http`) both take: the WAV is read in blocks
(:class:`~lipstream.wavfile.WavReader`) and pushed through one engine
:class:`~lipstream.core.session.Session` block by block, so memory does not grow with the
file beyond the frames themselves (with ``filter=offline``/``reference`` the engine also
holds the utterance's per-10-ms features until the end, by design). The engine's output
does not depend on how the audio is split, so this gives exactly the frames of analysing
the whole signal at once. A file whose sample rate the engine does not take is resampled
(:class:`~lipstream.wavfile.Resampler`, ``resample_poly``'s filter, block by block) to the
nearest rate it does; the JSON's ``sample_rate`` and every ``sample`` are then at that
rate.

Not part of :mod:`lipstream.core`: it reads files (:func:`analysis_chunks`) and decodes
WAV, which the pure core does not.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
from collections.abc import Iterator, Sequence
from typing import Any

from lipstream.core import sets
from lipstream.core.export import (
    DEFAULT_FORMAT,
    MEDIA_TYPES,
    TABULAR,
    check_format,
    enrich,
    render,
    render_timeline,
)
from lipstream.core.export.table import csv_body, csv_columns, csv_header, flatten
from lipstream.core.export.timeline import frames_inside, timeline
from lipstream.core.frames import AnalysisResult, Frame, FrameTrack
from lipstream.core.params import ALLOWED_RATES
from lipstream.core.session import Session
from lipstream.core.settings import SessionConfig, StreamSettings
from lipstream.wavfile import Resampler, WavReader, nearest_rate, read_blocks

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
        settings: StreamSettings | None = None,
        *,
        format: str = DEFAULT_FORMAT,
        **setting_fields: Any,
    ) -> None:
        """``settings``, or their fields as keywords (``fps=30, tuning={...}``)."""
        if settings is None:
            settings = StreamSettings(**setting_fields)
        elif setting_fields:
            raise TypeError(f"settings and {sorted(setting_fields)} both given")
        self.name = name
        self.format = check_format(format)
        self.settings = settings
        self.outputs = settings.output_set
        wanted = self.outputs if format in TABULAR else frozenset(sets.OUTPUTS)
        # key and lip height, and what the other sets are made from: the class and the form
        kept = sets.FRAME_OUTPUTS | (
            {"viseme", "mouth_form"} if wanted - sets.FRAME_OUTPUTS else set()
        )
        #: what the engine computes: the rest is derived when the output is written
        self._engine = dataclasses.replace(
            settings, outputs=tuple(o for o in sets.OUTPUTS if o in kept)
        )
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
        return SessionConfig(rate, "f32le", self._engine)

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


def analysis_chunks(
    path: str,
    settings: StreamSettings | None = None,
    *,
    preston_blair: bool = False,
    **kw: Any,
) -> Iterator[bytes]:
    """The export of the WAV file at ``path`` in pieces (settings, format and keywords:
    :class:`FileAnalysis`'s).

    The file is analysed, and the first piece made (so settings errors raise), before
    this returns."""
    fa = FileAnalysis(path, settings, **kw)
    for block in read_blocks(path):
        fa.push(block)
    # Rhubarb's soundFile is the absolute path
    chunks = fa.chunks(fa.finish(), os.path.abspath(path), preston_blair)
    first = next(chunks)
    return itertools.chain([first], chunks)


def analyze_file(
    path: str,
    settings: StreamSettings | None = None,
    *,
    preston_blair: bool = False,
    **kw: Any,
) -> bytes:
    """The export of the WAV file at ``path``, whole (as :func:`analysis_chunks`)."""
    return b"".join(analysis_chunks(path, settings, preston_blair=preston_blair, **kw))
