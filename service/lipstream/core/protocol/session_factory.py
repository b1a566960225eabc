"""The protocol's one door to the engine: what :class:`PublishProtocol` needs of a
session (:class:`SessionLike`), and a core :class:`~lipstream.core.session.Session` for a
validated ``start`` (:func:`default_session_factory`).

The engine (and numba with it) is imported when the first session is built, not when
this module is: decoding and encoding messages never loads it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol, TypeAlias, runtime_checkable

import numpy as np
import numpy.typing as npt

from lipstream.core.frames import Frame
from lipstream.core.params import Params
from lipstream.core.protocol.messages import Start

if TYPE_CHECKING:
    # formants imports the kernels (numba): for annotations only.
    from lipstream.core.formants import AnalysisKey, FrameFeatures
    from lipstream.core.tracker import LipHeightTracker, TrackOut


class SessionLike(Protocol):
    """What :class:`PublishProtocol` needs of :class:`lipstream.core.session.Session`."""

    @property
    def latency_ms(self) -> float | None: ...

    @property
    def latency_samples(self) -> int | None: ...

    @property
    def params(self) -> Params: ...

    def push(self, pcm: bytes) -> list[Frame]: ...

    def flush(self) -> list[Frame]: ...


@runtime_checkable
class BatchableSession(SessionLike, Protocol):
    """A session whose analysis can join other sessions' (:meth:`PublishProtocol.stage`)."""

    def frame_audio(self, data: bytes) -> npt.NDArray[np.float64]: ...

    def analysis_key(self) -> AnalysisKey: ...

    def batch_tracker(self) -> LipHeightTracker | None: ...

    def features_in(
        self, features: FrameFeatures, tracked: TrackOut | None = None
    ) -> list[Frame]: ...


SessionFactory: TypeAlias = Callable[[Start], SessionLike]


def default_session_factory(start: Start) -> SessionLike:
    """A core :class:`Session` for ``start``; raises InvalidInput on bad settings."""
    from lipstream.core.session import Session
    from lipstream.core.settings import SessionConfig

    # Only what the client asked for is computed (visemes and the sets cost).
    return Session(SessionConfig(start.sample_rate, start.encoding, start.settings))
