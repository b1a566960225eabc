"""Per-connection bounds the protocol enforces; the server adds its own.

These defaults are the server's too: ``lipstream.config.LimitsConfig`` takes them from
here, so PROTOCOL.md, the protocol and a default server agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final


@dataclass(frozen=True, slots=True)
class Limits:
    """Per-connection bounds enforced by the protocol (the server adds its own).

    Attributes:
        max_control_bytes: largest JSON text message accepted.
        max_audio_bytes: largest binary audio message accepted.
        max_session_s: most audio (seconds, by sample count) one session may send.
    """

    max_control_bytes: int = 4096
    #: 256 KiB: 8 s of 16 kHz s16le, 1.4 s of 48 kHz f32le. Clients send 10-100 ms
    #: chunks, so this only bounds what one message (times the server's queue of
    #: ``ws_max_queue`` messages) can make a connection hold.
    max_audio_bytes: int = 1 << 18
    #: Four hours of audio: a long recording session, not an unbounded one.
    max_session_s: float = 4 * 3600.0

    def __post_init__(self) -> None:
        if not 256 <= self.max_control_bytes <= 1 << 20:
            raise ValueError(f"max_control_bytes={self.max_control_bytes!r} not in 256..1048576")
        if not 1024 <= self.max_audio_bytes <= 1 << 26:
            raise ValueError(f"max_audio_bytes={self.max_audio_bytes!r} not in 1024..67108864")
        if not (math.isfinite(self.max_session_s) and self.max_session_s > 0):
            raise ValueError(f"max_session_s={self.max_session_s!r} must be > 0")


#: The defaults, as one shared (frozen) value.
DEFAULT_LIMITS: Final = Limits()
