"""Baselines computed in bench, for scale (not part of lipstream).

energy lip-flap: RMS over a 40 ms window centred on each frame time; key 0 below 10 % of the
utterance's peak RMS, 2 at or above 40 %, else 1; lip_height = RMS / peak. Offline (it needs
the utterance's peak), no smoothing: the simplest thing a game engine does.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from lipstream.core.params import DEFAULT_FPS

FLAP_WINDOW_S = 0.040
FLAP_CLOSED_BELOW = 0.10  # fraction of peak RMS
FLAP_OPEN_FROM = 0.40


def energy_flap(
    samples: npt.NDArray[np.float64], sample_rate: int, fps: int = DEFAULT_FPS
) -> list[dict[str, Any]]:
    """Frames in the `lipstream analyze` JSON format: frame, time, key, lip_height."""
    x = np.asarray(samples, dtype=np.float64)
    n_frames = int(np.floor(len(x) * fps / sample_rate)) + 1
    half = max(1, round(FLAP_WINDOW_S * sample_rate / 2))
    csum = np.concatenate([[0.0], np.cumsum(x * x)])
    centres = np.rint(np.arange(n_frames) * sample_rate / fps).astype(np.int64)
    lo = np.clip(centres - half, 0, len(x))
    hi = np.clip(centres + half, 0, len(x))
    rms = np.sqrt((csum[hi] - csum[lo]) / np.maximum(hi - lo, 1))
    peak = float(rms.max()) if rms.size else 0.0
    rel = rms / peak if peak > 0 else np.zeros_like(rms)
    keys = np.where(rel < FLAP_CLOSED_BELOW, 0, np.where(rel >= FLAP_OPEN_FROM, 2, 1))
    return [
        {"frame": i, "time": i / fps, "key": int(k), "lip_height": round(float(r), 4)}
        for i, (k, r) in enumerate(zip(keys, rel, strict=True))
    ]
