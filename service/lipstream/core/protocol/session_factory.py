"""The protocol's one door to the engine: a core :class:`~lipstream.core.session.Session`
for a validated ``start``.

The engine (and numba with it) is imported when the first session is built, not when
this module is: decoding and encoding messages never loads it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from lipstream.core.protocol.messages import Start
    from lipstream.core.protocol.publisher import SessionLike


def default_session_factory(start: Start) -> SessionLike:
    """A core :class:`Session` for ``start``; raises InvalidInput on bad settings."""
    from lipstream.core.session import Session, SessionConfig

    cfg = SessionConfig(
        sample_rate=start.sample_rate,
        encoding=start.encoding,
        fps=start.fps,
        lookahead_ms=start.lookahead_ms,
        gender=start.gender,
        filter=start.filter,
        tuning=dict(start.tuning),
        # Only what the client asked for is computed (visemes and the sets cost).
        outputs=frozenset(start.outputs),
    )
    return Session(cfg)
