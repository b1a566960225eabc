"""The batched path gives every session exactly what it computes alone."""

from __future__ import annotations

import numpy as np

from lipstream.core.batch import push_many
from lipstream.core.errors import InvalidInput
from lipstream.core.frames import Frame
from lipstream.core.session import Session, SessionConfig


def pcm(x: np.ndarray) -> bytes:
    return np.round(x * 32767).astype("<i2").tobytes()


def test_batched_equals_alone(
    speech: tuple[np.ndarray, int], natural_speech: tuple[np.ndarray, int]
) -> None:
    from scipy.signal import resample_poly

    x, sr = speech
    y, sr2 = natural_speech
    streams = [
        (pcm(x), sr, 2205),
        (pcm(x[::-1].copy()), sr, 441),
        (pcm(y), sr2, 1600),
        (pcm(resample_poly(y, 3, 1)), 48000, 4800),
    ]
    alone: list[list[Frame]] = []
    batched: list[list[Frame]] = [[] for _ in streams]
    sessions = []
    for data, rate, step in streams:
        s = Session(SessionConfig(sample_rate=rate))
        frames: list[Frame] = []
        for i in range(0, len(data), 2 * step):
            frames += s.push(data[i : i + 2 * step])
        alone.append(frames + s.flush())
        sessions.append(Session(SessionConfig(sample_rate=rate)))
    offsets = [0] * len(streams)
    while any(o < len(d) for o, (d, _, _) in zip(offsets, streams, strict=True)):
        items = []
        for k, (data, _, step) in enumerate(streams):
            if offsets[k] < len(data):
                items.append((sessions[k], data[offsets[k] : offsets[k] + 2 * step]))
                offsets[k] += 2 * step
        for (s, _), res in zip(items, push_many(items), strict=True):
            assert not isinstance(res, Exception)
            batched[sessions.index(s)] += res
    for k, s in enumerate(sessions):
        batched[k] += s.flush()
    assert batched == alone


def test_a_bad_chunk_touches_only_its_session(speech: tuple[np.ndarray, int]) -> None:
    x, sr = speech
    good, bad = Session(SessionConfig(sample_rate=sr)), Session(SessionConfig(sample_rate=sr))
    res = push_many([(good, pcm(x[:8000])), (bad, b"odd")])
    assert isinstance(res[1], InvalidInput) and "3 bytes" in str(res[1])
    ref = Session(SessionConfig(sample_rate=sr))
    assert res[0] == ref.push(pcm(x[:8000]))
