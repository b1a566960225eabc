"""What every export reads from the analyze JSON: frame indices, shapes, the audio end.

Time stays integer: frame ``i`` starts at ``i / fps`` s exactly; Rhubarb's formats count
in centiseconds (``rhubarb/src/time/centiseconds.h``), so cue times are the frame starts
rounded to the nearest centisecond (distinct for every allowed fps, ≤ 100), and the
audio end is *truncated* to a centisecond as Rhubarb's README says of its durations.
Frames starting at or after the end of the audio are not exported (Rhubarb's
animation never outlasts the recording).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

from lipstream.core import sets
from lipstream.core.errors import InvalidInput

US_PER_S: Final = 1_000_000
CS_PER_S: Final = 100
US_PER_CS: Final = US_PER_S // CS_PER_S


@dataclass(frozen=True, slots=True)
class Timeline:
    """The analyze JSON reduced to what the exporters need.

    Attributes:
        fps: frames per second of ``frames``.
        duration_us: length of the audio in microseconds.
        frames: the frame dicts inside the audio, in order (index = position).
        given_shapes, given_keys: the Rhubarb shape and the key image of each frame
            inside the audio, when known without frame dicts (a whole file's
            analysis: :meth:`lipstream.files.FileAnalysis.chunks`); else they
            are read from ``frames`` when asked for.
    """

    fps: int
    duration_us: int
    frames: Sequence[Mapping[str, Any]] = ()
    given_shapes: Sequence[str] | None = None
    given_keys: Sequence[int] | None = None

    def shapes(self) -> Sequence[str]:
        """The Rhubarb shape of each frame inside the audio (:func:`frame_shape`)."""
        if self.given_shapes is not None:
            return self.given_shapes
        return [frame_shape(f) for f in self.frames]

    def key_images(self) -> Sequence[int]:
        """The key image of each frame inside the audio (:func:`frame_key`)."""
        if self.given_keys is not None:
            return self.given_keys
        return [frame_key(f) for f in self.frames]

    @property
    def duration_cs(self) -> int:
        """Audio length truncated to centiseconds (Rhubarb's ``duration``)."""
        return self.duration_us // US_PER_CS

    def frame_cs(self, index: int) -> int:
        """Start of frame ``index`` in centiseconds, rounded half up."""
        return (2 * CS_PER_S * index + self.fps) // (2 * self.fps)


def timeline(result: Mapping[str, Any]) -> Timeline:
    """Check the analyze JSON and keep the frames that start inside the audio.

    Raises InvalidInput naming the first bad value (missing field, frames out of order).
    """
    fps = result.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, int) or fps <= 0:
        raise InvalidInput(f"fps={fps!r} is not a positive integer")
    frames = result.get("frames")
    if not isinstance(frames, list):
        raise InvalidInput(f"frames={type(frames).__name__} is not a list")
    for i, f in enumerate(frames):
        if not isinstance(f, Mapping) or f.get("frame") != i:
            got = f.get("frame") if isinstance(f, Mapping) else f
            raise InvalidInput(f"frames[{i}].frame={got!r}: frames must be numbered 0, 1, ...")
    dur = result.get("duration_s")
    if dur is None:  # an older JSON: the frames cover the audio
        duration_us = len(frames) * US_PER_S // fps
    elif isinstance(dur, (int, float)) and not isinstance(dur, bool) and dur >= 0:
        duration_us = round(dur * US_PER_S)
    else:
        raise InvalidInput(f"duration_s={dur!r} is not a non-negative number")
    return Timeline(fps, duration_us, frames[: frames_inside(len(frames), fps, duration_us)])


def frames_inside(n_frames: int, fps: int, duration_us: int) -> int:
    """How many of frames 0 .. ``n_frames`` − 1 start inside the audio
    (``frame · 10⁶ < duration_us · fps``)."""
    return max(0, min(n_frames, -(-duration_us * fps // US_PER_S)))


def frame_key(f: Mapping[str, Any]) -> int:
    """The key image of a frame dict (InvalidInput if absent or bad)."""
    k = f.get("key")
    if isinstance(k, bool) or k not in sets.KEYS:
        raise InvalidInput(f"frames[{f.get('frame')}].key={k!r} not in {sets.KEYS}")
    return int(k)


def frame_shape(f: Mapping[str, Any]) -> str:
    """The frame's Rhubarb shape: its ``rhubarb`` field, else derived by :mod:`sets` (from
    its class, key, lip height and mouth form)."""
    shape = f.get("rhubarb")
    if shape is None:
        return sets.rhubarb_shape(
            f.get("viseme"), frame_key(f), f.get("lip_height", 0.0), f.get("mouth_form")
        )
    if shape not in sets.RHUBARB_SHAPES:
        raise InvalidInput(
            f"frames[{f.get('frame')}].rhubarb={shape!r} not in {sets.RHUBARB_SHAPES}"
        )
    return str(shape)


@dataclass(frozen=True, slots=True)
class Cue:
    """One run of equal values: frames ``first`` .. ``first + count - 1``."""

    first: int
    count: int
    value: str


def runs(values: Sequence[str]) -> list[Cue]:
    """Join consecutive equal values (Rhubarb's ``JoiningContinuousTimeline``)."""
    out: list[Cue] = []
    for i, v in enumerate(values):
        if out and out[-1].value == v:
            last = out[-1]
            out[-1] = Cue(last.first, last.count + 1, v)
        else:
            out.append(Cue(i, 1, v))
    return out
