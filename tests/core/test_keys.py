"""What the key images mean (D10, ``keys="levels"``), stream starts, and low frame rates.

Known answers on hand-made ELT frames: a pause and a flagged power dip are closed, a
weak vowel is partly open, an open vowel open, a one-frame 1↔2 flicker is held; then the
real engine on exact zeros, faint noise and speech, and the look-ahead at 12 and 15 fps.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lipstream.core.analyze import analyze_samples
from lipstream.core.lipheight import EltFrame, Period
from lipstream.core.params import Lookahead, make_params
from lipstream.core.streaming import ABS_FLOOR_DBFS, FULL_SCALE_SINE_DB, LimitedFilter

LEVEL = 70.0  # speech level (dB, int16 mean square) of the hand-made frames
FLOOR = 20.0


def ef(i: int, height: float, db: float = LEVEL, **kw: object) -> EltFrame:
    base: dict[str, object] = dict(
        index=i,
        height=height,
        closure=False,
        silence=False,
        period=Period.VOWEL,
        f1=600.0,
        f2=1400.0,
        power_db=db,
        low_ratio=0.3,
        high_ratio=0.1,
        f0=120.0,
        voicing=0.8,
        level_db=LEVEL,
        floor_db=FLOOR,
    )
    base.update(kw)
    return EltFrame(**base)  # type: ignore[arg-type]


def run(frames: list[EltFrame], lookahead: Lookahead = 1) -> list[int]:
    filt = LimitedFilter(make_params(), lookahead)
    out = [k for f in frames for _, k, _ in filt.push(f)]
    out += [k for _, k, _ in filt.flush()]
    assert len(out) == len(frames)
    return out


def test_pause_weak_and_open_vowels() -> None:
    # a pause, a weak vowel (low height), an open vowel (high height), a pause
    hs = [0.0] * 3 + [0.2] * 4 + [0.55] * 4 + [0.0] * 3
    frames = []
    for i, h in enumerate(hs):
        if h == 0.0:
            frames.append(ef(i, h, db=FLOOR + 2, silence=True, period=Period.VOICELESS))
        else:
            frames.append(ef(i, h))
    assert run(frames) == [0] * 3 + [1] * 4 + [2] * 4 + [0] * 3


def test_a_flagged_dip_closes_and_an_unflagged_one_does_not() -> None:
    hs = [0.55, 0.55, 0.55, 0.15, 0.55, 0.55, 0.55, 0.15, 0.15, 0.55, 0.55]
    low = LEVEL - 8
    dbs = [LEVEL, LEVEL, LEVEL, low, LEVEL, LEVEL, LEVEL, low, low + 1, LEVEL, LEVEL]
    frames = [
        ef(i, h, db=d, closure=(i == 3)) for i, (h, d) in enumerate(zip(hs, dbs, strict=True))
    ]
    keys = run(frames)
    assert keys[3] == 0  # the flagged dip: the lips close, for one frame
    assert keys[7:9] == [1, 1]  # the same dip without the closure flag: partly open
    assert keys[:3] == [2, 2, 2] and keys[4:7] == [2, 2, 2] and keys[9:] == [2, 2]


def test_a_deep_flagged_frame_closes_without_being_a_minimum() -> None:
    dbs = [LEVEL, LEVEL - 20, LEVEL - 22, LEVEL - 15, LEVEL]
    frames = [ef(i, 0.5, db=d, closure=0 < i < 4) for i, d in enumerate(dbs)]
    assert run(frames)[1:4] == [0, 0, 0]


def test_one_frame_flicker_is_held() -> None:
    # 2 2 1 2 2: the lone 1 would be undone by the next frame, so it is held at 2
    hs = [0.55, 0.55, 0.2, 0.55, 0.55]
    assert run([ef(i, h) for i, h in enumerate(hs)]) == [2, 2, 2, 2, 2]
    # a 1 that lasts two frames is shown
    hs = [0.55, 0.55, 0.2, 0.2, 0.55, 0.55]
    assert run([ef(i, h) for i, h in enumerate(hs)]) == [2, 2, 1, 1, 2, 2]


def test_below_the_absolute_floor_is_closed_and_does_not_widen_the_range() -> None:
    faint = FULL_SCALE_SINE_DB + ABS_FLOOR_DBFS - 3.0
    frames = [ef(0, 3.0, db=faint, level_db=faint, floor_db=faint - 30.0)]
    frames += [ef(i, 0.5) for i in range(1, 5)]
    filt = LimitedFilter(make_params(), 1)
    out = [d for f in frames for d in filt.push(f)] + filt.flush()
    assert out[0][1] == 0 and out[0][2] == 0.0
    assert filt.hi < 3.0  # the faint frame's height never set the range
    assert [k for _, k, _ in out[1:]] == [2, 2, 2, 2]


def dbfs_noise(n: int, dbfs: float, seed: int = 0) -> np.ndarray:
    """White noise whose RMS is ``dbfs`` against a full-scale sine (floats in [-1, 1))."""
    rms = 10 ** (dbfs / 20) / math.sqrt(2)
    return np.random.default_rng(seed).normal(size=n) * rms


def test_stream_start_after_digital_silence(natural_speech: tuple[np.ndarray, int]) -> None:
    """Exact zeros, then -60 dBFS noise, then speech: closed until the voice, and the
    faint sound is never the widest opening."""
    x, sr = natural_speech
    x = x / np.max(np.abs(x)) * 0.5
    zeros, noise = np.zeros(sr), dbfs_noise(sr // 2, -60.0)
    sig = np.concatenate([zeros, noise, x])
    frames = analyze_samples(sig, sr, outputs=frozenset()).frames
    fps = 24
    before = [f for f in frames if f.sample < (zeros.size + noise.size) - sr * 0.05]
    assert len(before) >= fps  # 1.45 s of frames before the voice
    assert all(f.key == 0 for f in before)
    assert max(f.lip_height for f in before) == 0.0
    speech = [f for f in frames if f.sample >= zeros.size + noise.size]
    assert max(f.lip_height for f in speech) > 0.6
    assert any(f.key == 2 for f in speech)


@pytest.mark.parametrize("fps", [12, 15])
def test_low_frame_rates_keep_a_look_ahead(fps: int, speech: tuple[np.ndarray, int]) -> None:
    """The default 42 ms is less than a frame at 12 and 15 fps: it becomes one frame
    (it used to floor to 0, the degraded mode), and the JSON says so."""
    assert make_params(fps=fps).lookahead_frames == 1
    assert make_params(fps=fps, lookahead_ms=10.0).lookahead_frames == 1
    assert make_params(fps=fps, lookahead_ms=0.0).lookahead_frames == 0
    x, sr = speech
    res = analyze_samples(x, sr, fps=fps, outputs=frozenset())
    doc = res.to_json()
    assert doc["lookahead_frames"] == 1
    assert res.latency_ms is not None and res.latency_ms >= 1000.0 / fps
    keys = {f.key for f in res.frames}
    assert 0 in keys and 2 in keys
