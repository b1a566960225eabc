"""The engine as training and the benchmarks run it: the Session itself, every decided
frame kept with the cues it was decided from.

    frames = run_engine(samples, sr)        # list[Decided]: .ef (ELT frame), .key, .lip,
                                            # .viseme, .form, in frame order

:func:`run_engine` feeds one :class:`~lipstream.core.session.Session` (the code the server
and ``lipstream analyze`` run, stage for stage) with ``trace=True``, so what a model is
trained on and what a benchmark scores are what the product serves: the same key images,
the lip height rounded as it is sent, the viseme class and mouth form the stream carries.
The folds of leave-one-source-out validation put in other models (the D11 closure model,
the viseme model and its key rules); training records the viseme stage's inputs by
putting in a model that keeps them (:func:`training.visemes.extract`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from lipstream.core.labial import LabialModel
from lipstream.core.params import DEFAULT_FPS
from lipstream.core.session import Decided, Session
from lipstream.core.settings import SessionConfig, StreamSettings
from lipstream.core.visemes import VisemeModel

__all__ = ["Decided", "run_engine"]


def run_engine(
    samples: npt.NDArray[np.float64],
    sr: int,
    *,
    fps: int = DEFAULT_FPS,
    gender: str = "auto",
    lookahead_ms: float | None = None,
    chunk: int | None = None,
    labial: LabialModel | None = None,
    viseme_model: VisemeModel | None = None,
    key_rules: Mapping[str, bool] | None = None,
    **tuning: Any,
) -> list[Decided]:
    """Every frame the streaming engine decides for ``samples`` (floats in [-1, 1) at
    ``sr`` Hz), in order, each with its ELT frame.

    ``chunk`` (samples) feeds the audio in pieces (None: at once; the frames do not
    depend on it); ``labial``, ``viseme_model``, ``key_rules``: models in place of the
    packaged ones (:class:`~lipstream.core.session.Session`); ``tuning``: more engine
    settings (:data:`~lipstream.core.params.TUNING_PARAMS`, e.g. ``labial_closure=False``).
    """
    settings = StreamSettings(
        fps=fps,
        gender=gender,
        lookahead_ms=lookahead_ms,
        outputs=(),  # the frames' own fields are not read: the trace is
        tuning=tuning,
    )
    config = SessionConfig(sr, "f32le", settings)
    s = Session(config, labial=labial, viseme_model=viseme_model, key_rules=key_rules, trace=True)
    x = np.asarray(samples, dtype=np.float64)
    step = x.size if chunk is None else max(1, chunk)
    for i in range(0, x.size, max(1, step)):
        s.push(x[i : i + step])
    s.flush()
    assert s.trace is not None
    return s.trace
