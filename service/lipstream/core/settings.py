"""What a client chooses at the start of a stream, checked: :class:`SessionConfig`.

Its own module, apart from the engine (:mod:`lipstream.core.session`, which runs it), so
that what only needs the settings (the Python client writing the analyze JSON of a
stream) loads no compiled stage.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lipstream.core import sets
from lipstream.core.errors import InvalidInput
from lipstream.core.params import (
    DEFAULT_FPS,
    TOP_LEVEL_PARAMS,
    TUNING_PARAMS,
    Params,
    make_params,
)
from lipstream.core.pcm import ENCODINGS


@dataclass(frozen=True)
class SessionConfig:
    """What a client chooses at the start of a stream.  Validated on construction.

    ``tuning`` holds any further :class:`~lipstream.core.params.Params` fields
    (``tau1``, ``alpha``, ``smoothing``, ...), e.g. from the director console.
    ``outputs`` picks the per-frame fields beyond ``key`` and ``lip_height``
    (:data:`lipstream.core.sets.OUTPUTS`: viseme, oculus, rhubarb, arkit, ...).
    """

    sample_rate: int = 16000
    encoding: str = "s16le"
    fps: int = DEFAULT_FPS
    lookahead_ms: float | None = None
    gender: str = "auto"
    filter: str = "streaming"
    tuning: dict[str, Any] = field(default_factory=dict)
    outputs: frozenset[str] = sets.DEFAULT_OUTPUTS

    def __post_init__(self) -> None:
        if self.encoding not in ENCODINGS:
            raise InvalidInput(f"encoding={self.encoding!r} not in {ENCODINGS}")
        object.__setattr__(self, "outputs", sets.parse_outputs(self.outputs))
        object.__setattr__(self, "_params", self._make_params())

    def _make_params(self) -> Params:
        base: dict[str, Any] = {}
        if self.filter in ("reference", "eq2"):
            base = Params.paper().as_dict()
        for k in self.tuning:
            if k in TOP_LEVEL_PARAMS:
                raise InvalidInput(f"tuning may not set {k!r}; it is a setting of its own")
            if k not in TUNING_PARAMS:
                raise InvalidInput(f"unknown tuning setting {k!r}; known: {list(TUNING_PARAMS)}")
        return make_params(
            **{
                **base,
                "sample_rate": self.sample_rate,
                "fps": self.fps,
                "lookahead_ms": self.lookahead_ms,
                "gender": self.gender,
                "filter": self.filter,
                **self.tuning,
            }
        )

    @property
    def params(self) -> Params:
        p: Params = self.__dict__["_params"]
        return p
