"""The Session: chunk invariance, causality, latency, silence, bad input."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from lipstream.core.analyze import analyze_samples
from lipstream.core.errors import InvalidInput
from lipstream.core.frames import Frame
from lipstream.core.params import ALLOWED_FPS
from lipstream.core.session import Session, SessionClosed, SessionConfig


def run_chunks(x: np.ndarray, sr: int, sizes: list[int] | None, **cfg: object) -> list[Frame]:
    s = Session(SessionConfig(sample_rate=sr, encoding="s16le", **cfg))  # type: ignore[arg-type]
    pcm = np.round(x * 32767).astype("<i2")
    out: list[Frame] = []
    if sizes is None:
        out += s.push(pcm.tobytes())
    else:
        i = 0
        k = 0
        while i < pcm.size:
            n = sizes[k % len(sizes)]
            out += s.push(pcm[i : i + n].tobytes())
            i += n
            k += 1
    return out + s.flush()


def keys(frames: list[Frame]) -> list[tuple[int, int, int, float]]:
    return [(f.index, f.sample, f.key, f.lip_height) for f in frames]


@pytest.mark.parametrize("filt", ["streaming", "offline", "reference"])
def test_chunk_invariance_random_splits(speech: tuple[np.ndarray, int], filt: str) -> None:
    x, sr = speech
    whole = run_chunks(x, sr, None, filter=filt)
    rng = np.random.default_rng(7)
    sizes = [int(v) for v in rng.integers(1, 4000, size=300)]
    assert keys(run_chunks(x, sr, sizes, filter=filt)) == keys(whole)
    assert keys(run_chunks(x, sr, [160], filter=filt)) == keys(whole)


def test_one_sample_chunks(natural_speech: tuple[np.ndarray, int]) -> None:
    x, sr = natural_speech
    x = x[: sr // 2]
    assert keys(run_chunks(x, sr, [1])) == keys(run_chunks(x, sr, None))


def test_frames_once_in_order(speech: tuple[np.ndarray, int]) -> None:
    x, sr = speech
    frames = run_chunks(x, sr, [320])
    assert [f.index for f in frames] == list(range(len(frames)))
    assert len(frames) == -(-x.size * 24 // sr)
    assert all(f.sample == f.index * sr // 24 for f in frames)
    assert {f.key for f in frames} <= {0, 1, 2}
    assert all(0.0 <= f.lip_height <= 1.0 for f in frames)


@pytest.mark.parametrize("lookahead_ms", [0, 42, 125])
def test_causality(speech: tuple[np.ndarray, int], lookahead_ms: int) -> None:
    """Changing audio after t + latency cannot change frames before t."""
    x, sr = speech
    s = Session(SessionConfig(sample_rate=sr, encoding="f32le", lookahead_ms=lookahead_ms))
    lat = s.latency_samples
    assert lat is not None
    base = analyze_samples(x, sr, lookahead_ms=lookahead_ms).frames
    for cut_frame in (20, 45, 60):
        t = cut_frame * sr // 24
        y = x.copy()
        rng = np.random.default_rng(cut_frame)
        y[t + lat :] = rng.normal(size=y.size - t - lat) * 0.3
        got = analyze_samples(y, sr, lookahead_ms=lookahead_ms).frames
        assert keys(got[: cut_frame + 1]) == keys(base[: cut_frame + 1])
        assert keys(got) != keys(base)  # the change did reach later frames


def test_frames_emitted_as_soon_as_latency_allows(speech: tuple[np.ndarray, int]) -> None:
    x, sr = speech
    s = Session(SessionConfig(sample_rate=sr, encoding="f32le"))
    lat = s.latency_samples
    assert lat is not None
    hop = 64
    emitted: dict[int, int] = {}
    for i in range(0, x.size, hop):
        for f in s.push(x[i : i + hop].astype(np.float32)):
            emitted[f.index] = min(x.size, i + hop)
    for idx, at in emitted.items():
        assert at - idx * sr // 24 <= lat + hop


def test_latency_is_computed() -> None:
    def lat(**kw: object) -> float:
        v = Session(SessionConfig(**kw)).latency_ms  # type: ignore[arg-type]
        assert v is not None
        return v

    assert lat(lookahead_ms=0) < lat(lookahead_ms=42) < lat(lookahead_ms=84)
    assert lat(lookahead_ms=84) - lat(lookahead_ms=42) == pytest.approx(1000 / 24, abs=10.5)
    assert lat(tuning={"smoothing": 9}) > lat(tuning={"smoothing": 5})
    assert Session(SessionConfig(filter="offline")).latency_ms is None


@pytest.mark.parametrize("filt", ["streaming", "offline", "reference"])
def test_silence_is_closed(filt: str) -> None:
    sr = 16000
    frames = analyze_samples(np.zeros(sr * 2), sr, filter=filt).frames
    assert len(frames) == 48
    assert all(f.key == 0 for f in frames)


def test_low_noise_is_closed() -> None:
    sr = 16000
    x = np.random.default_rng(0).normal(size=sr * 2) * 10 ** (-50 / 20)
    frames = analyze_samples(x, sr).frames
    assert sum(f.key == 0 for f in frames) / len(frames) > 0.95


@pytest.mark.parametrize("lookahead_ms", [None, 0, 125])
def test_speech_moves_the_mouth(speech: tuple[np.ndarray, int], lookahead_ms: float | None) -> None:
    x, sr = speech
    ks = [f.key for f in analyze_samples(x, sr, lookahead_ms=lookahead_ms).frames]
    assert ks.count(2) > 5 and ks.count(0) > 5
    changes = sum(a != b for a, b in itertools.pairwise(ks))
    assert changes > 10


def test_bad_chunk_leaves_session_unchanged(speech: tuple[np.ndarray, int]) -> None:
    x, sr = speech
    pcm = np.round(x * 32767).astype("<i2").tobytes()
    s = Session(SessionConfig(sample_rate=sr))
    out = s.push(pcm[:20000])
    with pytest.raises(InvalidInput, match="3 bytes"):
        s.push(b"abc")
    out += s.push(pcm[20000:]) + s.flush()
    assert keys(out) == keys(run_chunks(x, sr, None))


def test_push_after_flush() -> None:
    s = Session(SessionConfig())
    s.flush()
    with pytest.raises(SessionClosed):
        s.push(b"\x00\x00")


def test_empty_stream() -> None:
    s = Session(SessionConfig())
    assert s.push(b"") == []
    assert s.flush() == []


@pytest.mark.parametrize("sr", [8000, 16000, 22050, 24000, 32000, 44100, 48000])
def test_all_rates(speech: tuple[np.ndarray, int], sr: int) -> None:
    from scipy.signal import resample_poly

    x, sr0 = speech
    y = resample_poly(x, sr, sr0)
    frames = analyze_samples(y, sr).frames
    ks = [f.key for f in frames]
    assert ks.count(2) > 5 and ks.count(0) > 5


@pytest.mark.parametrize("fps", ALLOWED_FPS)
def test_frame_rates(speech: tuple[np.ndarray, int], fps: int) -> None:
    """Every allowed frame rate, with every default output (at 12 and 15 fps two of the
    viseme model's 24 fps context offsets round to the same frame: it still gets one cue
    vector per offset; the shapes once disagreed there and the session raised)."""
    x, sr = speech
    frames = analyze_samples(x, sr, fps=fps).frames
    assert len(frames) == -(-x.size * fps // sr)
    assert frames[10].time == pytest.approx(10 / fps)
    assert {f.key for f in frames} == {0, 1, 2}
    assert len({f.to_dict()["viseme"] for f in frames}) >= 3


def test_gender_auto_does_not_depend_on_chunks(female_speech: tuple[np.ndarray, int]) -> None:
    """gender=auto decides per frame from the pitch votes so far, not per push."""
    x, sr = female_speech
    whole = run_chunks(x, sr, None, gender="auto")
    assert keys(run_chunks(x, sr, [517, 3001, 64], gender="auto")) == keys(whole)
    assert keys(whole) != keys(run_chunks(x, sr, None, gender="male"))
