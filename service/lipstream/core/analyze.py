"""Whole-file analysis: the same :class:`Session` the server runs, fed at once."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from lipstream.core.frames import AnalysisResult
from lipstream.core.params import DEFAULT_FPS
from lipstream.core.session import Session
from lipstream.core.settings import SessionConfig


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
