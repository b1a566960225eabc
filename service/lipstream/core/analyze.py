"""Whole-file analysis: the same :class:`Session` the server runs, fed at once."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from lipstream.core.frames import Frame
from lipstream.core.params import DEFAULT_FPS, Params
from lipstream.core.session import Session, SessionConfig

JSON_VERSION = 1


@dataclass(frozen=True)
class AnalysisResult:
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


def analyze_samples(
    samples: npt.NDArray[np.generic],
    sample_rate: int,
    *,
    fps: int = DEFAULT_FPS,
    gender: str = "auto",
    filter: str = "streaming",
    lookahead_ms: float | None = None,
    outputs: frozenset[str] | None = None,
    **tuning: Any,
) -> AnalysisResult:
    """Analyse a whole mono signal (int16, or float in [-1, 1]).

    ``outputs``: per-frame fields beyond key and lip height (default: all of
    :data:`lipstream.core.sets.OUTPUTS`)."""
    cfg = SessionConfig(
        sample_rate=sample_rate,
        encoding="f32le",
        fps=fps,
        lookahead_ms=lookahead_ms,
        gender=gender,
        filter=filter,
        tuning=tuning,
        **({} if outputs is None else {"outputs": outputs}),
    )
    s = Session(cfg)
    x = np.asarray(samples)
    frames = s.push(x) + s.flush()
    return AnalysisResult(frames, cfg.params, s.latency_ms, int(x.size))
