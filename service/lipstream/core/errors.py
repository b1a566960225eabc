"""One exception root for the engine.

    LipstreamError
    └── InvalidInput      bad audio or a bad setting from the caller (a ValueError)

Every message names the bad value, e.g. ``sample_rate=11025 not in (8000, 16000, ...)``.
A :class:`InvalidInput` raised by :meth:`Session.push` leaves the session unchanged:
the offending chunk is refused whole and the session can go on.
"""


class LipstreamError(Exception):
    """Root of every error the engine raises on purpose."""


class InvalidInput(LipstreamError, ValueError):
    """The caller gave bad audio or a bad setting; the message names the value."""
