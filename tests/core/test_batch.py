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


def test_one_tracker_call_a_tick_gives_each_session_its_frames(
    speech: tuple[np.ndarray, int],
    natural_speech: tuple[np.ndarray, int],
    female_speech: tuple[np.ndarray, int],
) -> None:
    """push_many runs the tracker once a tick for every session (``batch.track_many``):
    sessions of different audio, rates, genders and chunk sizes, some with nothing new
    in a tick (an empty chunk, or too few samples for a window), and a whole-utterance
    session that tracks nothing, each get the frames they get alone."""
    from lipstream.core import batch, tracker

    x, sr = speech
    y, sr2 = natural_speech
    z, sr3 = female_speech
    streams = [  # (audio, rate, settings, bytes per push: many windows to none)
        (pcm(y), sr2, {}, 3200),
        (pcm(x), sr, {"gender": "male"}, 882),
        (pcm(z), sr3, {}, 8820),
        (pcm(z[::-1].copy()), sr3, {"gender": "female", "tuning": {"power": "fixed"}}, 90),
        (pcm(y[::-1].copy()), sr2, {"filter": "reference"}, 6400),
    ]

    def config(rate: int, settings: dict[str, object]) -> SessionConfig:
        return SessionConfig(sample_rate=rate, **settings)

    alone: list[list[Frame]] = []
    for data, rate, settings, step in streams:
        s = Session(config(rate, settings))
        frames: list[Frame] = []
        for i in range(0, len(data), step):
            frames += s.push(data[i : i + step])
        alone.append(frames + s.flush())
    sessions = [Session(config(rate, settings)) for _, rate, settings, _ in streams]
    assert sessions[-1].batch_tracker() is None and sessions[0].batch_tracker() is not None
    calls: list[np.ndarray] = []
    track_loop = tracker.track_loop  # (what tracker.track runs, and batch.track_many)
    table = tracker.Table()

    def counted(records: np.ndarray, slots: np.ndarray, *rest: np.ndarray) -> object:
        assert records is table.records
        calls.append(rest[1].copy())  # the counts
        return track_loop(records, slots, *rest)

    batched: list[list[Frame]] = [[] for _ in streams]
    offsets = [0] * len(streams)
    tick = 0
    rng = np.random.default_rng(2)
    try:
        tracker.track_loop = counted
        while any(o < len(d) for o, (d, *_) in zip(offsets, streams, strict=True)):
            items = []
            for k, (data, _, _, step) in enumerate(streams):
                if offsets[k] >= len(data):
                    continue
                if rng.random() < 0.25:  # nothing new this tick
                    items.append((sessions[k], b""))
                    continue
                items.append((sessions[k], data[offsets[k] : offsets[k] + step]))
                offsets[k] += step
            for (s, _), res in zip(items, batch.push_many(items, table), strict=True):
                assert not isinstance(res, Exception)
                batched[sessions.index(s)] += res
            tick += 1
    finally:
        tracker.track_loop = track_loop
    for k, s in enumerate(sessions):
        batched[k] += s.flush()
    assert batched == alone
    assert all(len(f) > 20 for f in alone), [len(f) for f in alone]
    assert len(calls) == tick  # one tracker call a tick, for every session that tracks
    assert max(len(c) for c in calls) == len(streams) - 1
    assert sum((c == 0).sum() for c in calls) > 10  # sessions without new frames took part
    assert len(table) == 0  # every session's slot freed by its flush


def test_sessions_come_and_go_between_ticks(
    speech: tuple[np.ndarray, int], natural_speech: tuple[np.ndarray, int]
) -> None:
    """Sessions that start late, end early (their slots freed by flush and handed to
    sessions that start after) and skip ticks share one table across ticks: each gets the
    frames it gets alone, and a slot is only ever tracked for its session of the time."""
    from lipstream.core import tracker

    x, sr = speech
    y, sr2 = natural_speech
    # (audio, rate, bytes per push, first tick, pushes before its flush; None: all)
    plan = [
        (pcm(y), sr2, 3200, 0, 12),  # never idle: gone after tick 11
        (pcm(x), sr, 1764, 0, None),
        (pcm(y[::-1].copy()), sr2, 3200, 2, 18),
        (pcm(x[::-1].copy()), sr, 882, 13, None),  # after the first has gone: its slot
        (pcm(y), sr2, 320, 21, None),
        (pcm(x), sr, 4410, 22, 8),
    ]

    def chunks(k: int) -> list[bytes]:
        data, _, step, _, pushes = plan[k]
        out = [data[i : i + step] for i in range(0, len(data), step)]
        return out if pushes is None else out[:pushes]

    alone = []
    for k, (_, rate, *_) in enumerate(plan):
        s = Session(SessionConfig(sample_rate=rate))
        alone.append([f for c in chunks(k) for f in s.push(c)] + s.flush())
    table = tracker.Table()
    live: dict[int, tuple[Session, list[bytes]]] = {}
    got: list[list[Frame]] = [[] for _ in plan]
    slots: dict[int, int] = {}
    rng = np.random.default_rng(5)
    for tick in range(1000):
        for k, (_, rate, _, first, _) in enumerate(plan):
            if tick == first:
                live[k] = (Session(SessionConfig(sample_rate=rate), table=table), chunks(k))
        items, who = [], []
        for k, (s, todo) in live.items():
            if k and rng.random() < 0.2:  # idle this tick
                items.append((s, b""))
            else:
                items.append((s, todo.pop(0)))
            who.append(k)
        for k, res in zip(who, push_many(items, table), strict=True):
            assert not isinstance(res, Exception)
            got[k] += res
            tr = live[k][0].batch_tracker()
            assert tr is not None and tr.table is table
            slots[k] = tr.slot
        for k in [k for k, (_, todo) in live.items() if not todo]:
            got[k] += live.pop(k)[0].flush()
        if not live and tick > 22:
            break
    assert not live and len(table) == 0
    assert slots[3] == slots[0]  # a freed slot handed out again
    for k in range(len(plan)):
        assert got[k] == alone[k], k
    assert all(len(g) > 15 for g in alone), [len(g) for g in alone]
