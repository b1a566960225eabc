"""training.engine runs the Session itself: what training and the benchmarks read of a
frame is what the stream sends."""

from __future__ import annotations

import numpy as np

from lipstream.core.analyze import analyze_samples
from lipstream.core.session import Session, SessionConfig
from training.engine import run_engine


def test_the_engine_of_training_is_the_stream(natural_speech: tuple[np.ndarray, int]) -> None:
    x, sr = natural_speech
    traced = run_engine(x, sr, chunk=1000)
    served = analyze_samples(x, sr, outputs=frozenset({"viseme", "mouth_form"})).frames
    assert [d.ef.index for d in traced] == [f.index for f in served]
    assert [(d.key, d.lip, d.viseme) for d in traced] == [
        (f.key, f.lip_height, f.extra["viseme"]) for f in served
    ]
    # the heard form, before the sets clip and round it for the wire
    got = np.array([d.form for d in traced])
    sent = np.array([f.extra["mouth_form"] for f in served])
    assert np.isfinite(got).all() and np.abs(np.clip(got, -1, 1) - sent).max() <= 5e-5


def test_keeping_the_trace_changes_no_frame(natural_speech: tuple[np.ndarray, int]) -> None:
    x, sr = natural_speech
    cfg = SessionConfig(sample_rate=sr)
    plain, traced = Session(cfg), Session(cfg, trace=True)
    assert plain.trace is None
    a = plain.push(x) + plain.flush()
    b = traced.push(x) + traced.flush()
    assert a == b and traced.trace is not None and len(traced.trace) == len(b)
