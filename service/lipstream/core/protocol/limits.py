"""Per-connection bounds the protocol enforces (§Limits); the server adds its own."""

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
    max_audio_bytes: int = 1 << 20
    max_session_s: float = 3600.0

    def __post_init__(self) -> None:
        if not 256 <= self.max_control_bytes <= 1 << 20:
            raise ValueError(f"max_control_bytes={self.max_control_bytes!r} not in 256..1048576")
        if not 1024 <= self.max_audio_bytes <= 1 << 26:
            raise ValueError(f"max_audio_bytes={self.max_audio_bytes!r} not in 1024..67108864")
        if not (math.isfinite(self.max_session_s) and self.max_session_s > 0):
            raise ValueError(f"max_session_s={self.max_session_s!r} must be > 0")


#: The defaults, as one shared (frozen) value.
DEFAULT_LIMITS: Final = Limits()
