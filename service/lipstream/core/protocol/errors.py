"""Protocol errors: the codes of ``error`` messages, their close codes, and the exceptions.

A client mistake becomes a :class:`ProtocolError` (then an ``error`` message and a close);
a server-code mistake raises :class:`InvalidState`.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from typing import Final

from lipstream.core.errors import LipstreamError

#: Longest repr of a client value quoted back in an error message.
MAX_ECHO: Final = 60


class ErrorCode(enum.Enum):
    """Error codes of ``error`` messages (§Errors), each with its WebSocket close code."""

    MALFORMED = "malformed"  #: not JSON, not an object, a field of the wrong type
    UNKNOWN_TYPE = "unknown_type"  #: ``type`` is not a message we know
    UNSUPPORTED_VERSION = "unsupported_version"  #: ``v`` not in SUPPORTED_VERSIONS
    BAD_STATE = "bad_state"  #: audio before start, a second start, ...
    BAD_SETTINGS = "bad_settings"  #: start with settings the engine refuses
    BAD_AUDIO = "bad_audio"  #: partial samples, non-finite floats
    TOO_BIG = "too_big"  #: a message over the size limit
    SESSION_TOO_LONG = "session_too_long"  #: more audio than limits.max_session_s
    IDLE_TIMEOUT = "idle_timeout"  #: nothing received for limits.idle_timeout_s
    UNAUTHORIZED = "unauthorized"  #: no or invalid token (auth on)
    FORBIDDEN = "forbidden"  #: token for another room or role; Origin not allowed
    CAPACITY = "capacity"  #: server or client-address session limit reached
    RATE_LIMITED = "rate_limited"  #: more messages per second than limits.max_messages_per_s
    INTERNAL = "internal"  #: our bug; details are in the server log, never on the wire


#: Close code sent after each error (§Close codes). 4xxx are private-use (RFC 6455 §7.4.2),
#: numbered after the nearest HTTP status so they are easy to remember.
CLOSE_CODES: Final[Mapping[ErrorCode, int]] = {
    ErrorCode.MALFORMED: 4400,
    ErrorCode.UNKNOWN_TYPE: 4400,
    ErrorCode.UNSUPPORTED_VERSION: 4400,
    ErrorCode.BAD_STATE: 4409,
    ErrorCode.BAD_SETTINGS: 4422,
    ErrorCode.BAD_AUDIO: 4422,
    ErrorCode.TOO_BIG: 1009,
    ErrorCode.SESSION_TOO_LONG: 4413,
    ErrorCode.IDLE_TIMEOUT: 4408,
    ErrorCode.UNAUTHORIZED: 4401,
    ErrorCode.FORBIDDEN: 4403,
    ErrorCode.CAPACITY: 1013,
    ErrorCode.RATE_LIMITED: 4429,
    ErrorCode.INTERNAL: 1011,
}
CLOSE_NORMAL: Final = 1000
CLOSE_GOING_AWAY: Final = 1001


class ProtocolError(LipstreamError):
    """A peer broke the protocol. ``code`` says how; ``message`` names the bad value."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(f"{code.value}: {message}")
        self.code = code
        self.message = message


class InvalidState(LipstreamError):
    """The server code used a :class:`PublishProtocol` wrongly (our bug, not the client's)."""


def echo(value: object) -> str:
    """``repr(value)`` cut to :data:`MAX_ECHO` characters, for error messages."""
    r = repr(value)
    return r if len(r) <= MAX_ECHO else r[: MAX_ECHO - 3] + "..."
