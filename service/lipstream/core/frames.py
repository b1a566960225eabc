"""The mouth-state frame: what every stage downstream of the filter passes on."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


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
