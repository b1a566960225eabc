"""Analyze JSONs for the export tests: synthetic, seeded, with every class and key."""

from __future__ import annotations

import random
from typing import Any

import pytest

from lipstream.core import sets

VOICE_CLASSES = [v for v in sets.VISEMES if v != "silent"]


def make_result(
    n: int = 120,
    fps: int = 24,
    seed: int = 1,
    classes: bool = True,
    extra_s: float = 0.013,
    forms: bool = False,
) -> dict[str, Any]:
    """An analyze JSON (as AnalysisResult.to_json makes it) with runs of random states;
    with ``forms`` each frame has a heard ``mouth_form`` too (−1 .. 1, or null: none)."""
    rng = random.Random(seed)
    rate = 16000
    frames: list[dict[str, Any]] = []
    while len(frames) < n:
        run = rng.randint(1, 6)
        silent = rng.random() < 0.2
        viseme = "silent" if silent else rng.choice(VOICE_CLASSES)
        key = 0 if silent else rng.choice(sets.KEYS)
        for _ in range(run):
            i = len(frames)
            h = 0.0 if silent else round(rng.uniform(0.05, 1.0), 4)
            f: dict[str, Any] = {
                "frame": i,
                "time": round(i / fps, 6),
                "sample": i * rate // fps,
                "key": key,
                "lip_height": h,
            }
            if classes:
                f["viseme"] = viseme
            frames.append(f)
    frames = frames[:n]
    if forms:  # drawn after the frames, so that the frames are those without forms
        for f in frames:
            f["mouth_form"] = None if rng.random() < 0.1 else round(rng.uniform(-1.0, 1.0), 4)
    duration = n / fps + extra_s
    return {
        "version": 1,
        "fps": fps,
        "sample_rate": rate,
        "latency_ms": 41.667,
        "filter": "streaming",
        "lookahead_frames": 1,
        "gender": "auto",
        "duration_s": round(duration, 6),
        "frames": frames,
    }


@pytest.fixture(
    params=[
        (24, True, False),
        (30, False, False),
        (60, True, False),
        (12, True, False),
        (24, True, True),
        (30, False, True),
    ],
    ids=lambda p: f"{p}",
)
def result(request: pytest.FixtureRequest) -> dict[str, Any]:
    fps, classes, forms = request.param
    return make_result(n=3 * fps, fps=fps, seed=fps, classes=classes, forms=forms)


@pytest.fixture
def make() -> Any:
    """The :func:`make_result` factory, for tests that need a particular JSON."""
    return make_result
