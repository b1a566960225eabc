"""The do-nothing engine of ``bench/load.py``: the server's transport without its DSP.

:class:`NullSession` keeps the engine's frame clock (frame ``n`` describes sample
``floor(n · rate / fps)``), announces the real session's latency and emits frame ``n``
as soon as ``latency_samples`` of audio after that sample have arrived, as the streaming
filter does at worst. Every frame carries the same values, taken once per process from a
real analysis, so its messages have the real ones' fields and sizes (encoding costs the
same) while decoding, framing, LPC, the filter and the visemes cost nothing. A load run
with it measures sockets, websockets, the protocol and the server's own Python; the
difference to a run with the real engine is the engine.

``serve(port)`` runs ``lipstream serve``'s own process code (``serve_process``) with this
engine; ``python -m bench.load --_server PORT`` calls it.
"""

from __future__ import annotations

import functools
import math
import os
from typing import Any

import numpy as np

from lipstream.core.frames import Frame
from lipstream.core.params import Params
from lipstream.core.protocol import (
    SAMPLE_WIDTH,
    SessionLike,
    Start,
    StreamSettings,
    default_session_factory,
)


@functools.cache
def _template(sample_rate: int, fps: int) -> tuple[int, float, tuple[tuple[str, Any], ...]]:
    """(key, lip height, extra outputs) of a real open-vowel frame at these settings."""
    s = default_session_factory(Start(sample_rate, settings=StreamSettings(fps=fps)))
    t = np.arange(sample_rate // 2) / sample_rate
    x = 0.4 * np.sin(2 * np.pi * 150 * t) + 0.3 * np.sin(2 * np.pi * 700 * t)
    frames = s.push((x * 20000).astype("<i2").tobytes()) + s.flush()
    f = frames[len(frames) // 2]
    return f.key, f.lip_height, tuple(f.extra.items())


class NullSession:
    """A :class:`~lipstream.core.protocol.SessionLike` that does no DSP (see the module)."""

    def __init__(self, start: Start) -> None:
        real = default_session_factory(start)  # validates the settings, as the engine would
        self._params: Params = real.params
        self._latency_ms = real.latency_ms
        self._latency = real.latency_samples or 0
        self._width = SAMPLE_WIDTH[start.encoding]
        self._rate, self._fps = start.sample_rate, start.fps
        self._key, self._lip, self._extra = _template(start.sample_rate, start.fps)
        self._samples = 0
        self._next = 0  # next frame to emit

    @property
    def latency_ms(self) -> float | None:
        return self._latency_ms

    @property
    def latency_samples(self) -> int | None:
        return self._latency

    @property
    def params(self) -> Params:
        return self._params

    def _frame(self, n: int) -> Frame:
        sample = n * self._rate // self._fps
        return Frame(n, sample, n / self._fps, self._key, self._lip, dict(self._extra))

    def _upto(self, last: int) -> list[Frame]:
        out = [self._frame(n) for n in range(self._next, last)]
        self._next = max(self._next, last)
        return out

    def push(self, pcm: bytes) -> list[Frame]:
        self._samples += len(pcm) // self._width
        ready = self._samples - self._latency  # frames at samples < ready are decided
        return self._upto(math.ceil(ready * self._fps / self._rate) if ready > 0 else 0)

    def flush(self) -> list[Frame]:
        return self._upto(math.ceil(self._samples * self._fps / self._rate))


def null_session_factory(start: Start) -> SessionLike:
    return NullSession(start)


def serve(port: int) -> int:
    """``lipstream serve --host 127.0.0.1 --port PORT`` with the do-nothing engine."""
    from lipstream import config
    from lipstream.server.process import serve_process

    cfg = config.load(env=os.environ).with_(
        server={"host": "127.0.0.1", "port": port, "log_level": "warning"}
    )
    return serve_process(cfg, session_factory=null_session_factory)
