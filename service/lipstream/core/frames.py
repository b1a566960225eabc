"""The mouth-state frame: what every stage downstream of the filter passes on; a compact
track of many (:class:`FrameTrack`), and the analyze JSON of a stream's frames
(:class:`AnalysisResult`)."""

from __future__ import annotations

from array import array
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, overload

from lipstream.core.params import Params


@dataclass(frozen=True, slots=True)
class Frame:
    """One output frame of mouth state.

    Attributes:
        index: frame number from the start of the stream (0, 1, 2, ...), at ``fps``.
        sample: the audio sample position (at the input sample rate) this frame
            describes, ``floor(index * sample_rate / fps)``.
        time: ``index / fps`` in seconds (the same instant as ``sample``).
        key: key image: 0 closed, 1 partly open, 2 open.
        lip_height: continuous lip height, 0 (closed) .. 1 (widest), for jaw bones
            and Live2D-style mouth-open parameters.
        extra: optional per-frame outputs added by later stages (viseme class,
            standard-set weights); keys are the JSON field names.
    """

    index: int
    sample: int
    time: float
    key: int
    lip_height: float
    extra: dict[str, Any] = field(default_factory=dict, compare=True)

    def to_dict(self) -> dict[str, Any]:
        """The ``lipstream analyze`` JSON form of this frame."""
        d: dict[str, Any] = {
            "frame": self.index,
            "time": round(self.time, 6),
            "sample": self.sample,
            "key": self.key,
            "lip_height": round(self.lip_height, 4),
        }
        d.update(self.extra)
        return d


#: ``FrameTrack``'s code for a frame whose ``viseme`` is ``None`` (no class known).
_NO_VISEME: Final = -1
#: The ``extra`` fields a FrameTrack keeps (in the order the engine gives them).
_KEPT: Final = ((), ("viseme",), ("viseme", "mouth_form"))


class FrameTrack(Sequence[Frame]):
    """Frames kept compactly: 34 bytes a frame in typed arrays (42 with the mouth form),
    not a Python object each.

    For a whole file's frames (``lipstream analyze``, ``POST /v1/analyze``): a
    30-minute file at 24 fps is 43 200 frames, 1.8 MiB here against some 20 MiB as
    :class:`Frame` objects. Holds frames whose ``extra`` is empty, only the ``viseme``
    class, or the ``viseme`` and the ``mouth_form`` (what the engine gives when no other
    standard-set field is asked of it; those are derived from these when the output is
    written), all frames alike. Indexing gives :class:`Frame` objects equal to those
    appended; :meth:`dicts` gives their :meth:`Frame.to_dict` without making them.
    """

    def __init__(self, visemes: Sequence[str]) -> None:
        """``visemes``: every class a frame's ``viseme`` may name (its code here)."""
        self._classes = tuple(visemes)
        self._code = {v: i for i, v in enumerate(self._classes)}
        self._index = array("q")
        self._sample = array("q")
        self._time = array("d")
        self._key = array("b")
        self._lip = array("d")
        self._viseme = array("b")
        self._form = array("d")
        #: the ``extra`` fields every frame carries (None until the first frame)
        self._fields: tuple[str, ...] | None = None

    def extend(self, frames: Iterable[Frame]) -> None:
        for f in frames:
            names = tuple(f.extra)
            if self._fields is None:
                if names not in _KEPT:
                    raise ValueError(
                        f"frame {f.index}: extra={sorted(f.extra)}; a FrameTrack keeps "
                        f"one of {_KEPT}"
                    )
                self._fields = names
            if names != self._fields:
                raise ValueError(
                    f"frame {f.index}: extra={sorted(f.extra)}; every frame of a FrameTrack "
                    f"has the fields {list(self._fields)}"
                )
            self._index.append(f.index)
            self._sample.append(f.sample)
            self._time.append(f.time)
            self._key.append(f.key)
            self._lip.append(f.lip_height)
            v = f.extra.get("viseme")
            self._viseme.append(_NO_VISEME if v is None else self._code[v])
            if "mouth_form" in f.extra:
                self._form.append(f.extra["mouth_form"])

    def __len__(self) -> int:
        return len(self._index)

    def _extra(self, i: int) -> dict[str, Any]:
        if not self._fields:
            return {}
        code = self._viseme[i]
        out: dict[str, Any] = {"viseme": None if code == _NO_VISEME else self._classes[code]}
        if len(self._fields) == 2:
            out["mouth_form"] = self._form[i]
        return out

    @overload
    def __getitem__(self, i: int) -> Frame: ...
    @overload
    def __getitem__(self, i: slice) -> list[Frame]: ...
    def __getitem__(self, i: int | slice) -> Frame | list[Frame]:
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} of {len(self)}")
        return Frame(
            self._index[i],
            self._sample[i],
            self._time[i],
            self._key[i],
            self._lip[i],
            self._extra(i),
        )

    def dicts(self, start: int, stop: int) -> list[dict[str, Any]]:
        """``[f.to_dict() for f in self[start:stop]]``, without the Frame objects."""
        return [self[i].to_dict() for i in range(*slice(start, stop).indices(len(self)))]


#: The analyze JSON's ``version``.
JSON_VERSION = 1


@dataclass(frozen=True)
class AnalysisResult:
    """A stream's frames with what the analyze JSON says of them (:meth:`to_json`): the
    settings that made them, the latency and the audio's length (samples)."""

    #: a list, or a :class:`~lipstream.core.frames.FrameTrack` (whole files)
    frames: Sequence[Frame]
    params: Params
    latency_ms: float | None  # None for the offline filters (whole utterance)
    n_samples: int

    def to_json(self) -> dict[str, Any]:
        """The ``lipstream analyze`` JSON (contract: fields are only ever added)."""
        p = self.params
        # The whole-file filters (offline, reference, eq2) decide every frame once the
        # file has ended: frame 0 waited for all of it, so their latency, the most audio
        # a frame needed after its instant, is the file's length (PROTOCOL.md §The
        # analyze JSON). A number for every filter: the field has always been one.
        duration_ms = 1000.0 * self.n_samples / p.sample_rate
        return {
            "version": JSON_VERSION,
            "fps": p.fps,
            "sample_rate": p.sample_rate,
            "latency_ms": round(self.latency_ms if self.latency_ms is not None else duration_ms, 3),
            "filter": p.filter,
            "lookahead_frames": p.lookahead_frames if p.filter == "streaming" else None,
            "gender": p.gender,
            "duration_s": round(self.n_samples / p.sample_rate, 6),
            "frames": [f.to_dict() for f in self.frames],
        }
