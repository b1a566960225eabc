"""Whole-file analysis: the same :class:`Session` the server runs, fed at once."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
import numpy.typing as npt

from lipstream.core.frames import AnalysisResult
from lipstream.core.params import DEFAULT_FPS
from lipstream.core.session import Session
from lipstream.core.settings import DEFAULT_OUTPUTS, SessionConfig, StreamSettings


def analyze_samples(
    samples: npt.NDArray[np.generic],
    sample_rate: int,
    settings: StreamSettings | None = None,
    *,
    fps: int = DEFAULT_FPS,
    gender: str = "auto",
    filter: str = "streaming",
    lookahead_ms: float | None = None,
    outputs: Iterable[str] = DEFAULT_OUTPUTS,
    **tuning: Any,
) -> AnalysisResult:
    """Analyse a whole mono signal (int16, or float in [-1, 1]) with ``settings``, or
    with the settings' fields given as keywords (the tuning names among them:
    ``analyze_samples(x, sr, fps=30, tau1=0.02)``).

    ``outputs``: per-frame fields beyond key and lip height (default: all of
    :data:`lipstream.core.sets.OUTPUTS`)."""
    if settings is None:
        settings = StreamSettings(
            fps=fps,
            gender=gender,
            filter=filter,
            lookahead_ms=lookahead_ms,
            outputs=tuple(outputs),
            tuning=tuning,
        )
    cfg = SessionConfig(sample_rate, "f32le", settings)
    s = Session(cfg)
    x = np.asarray(samples)
    frames = s.push(x) + s.flush()
    return AnalysisResult(frames, cfg.params, s.latency_ms, int(x.size))
