"""Optional access control: HS256 tokens naming a room and a role, and an Origin allow-list.

A token is a JWT (HS256, ``auth.secret``) with claims::

    {"room": "stage-1", "role": "publish" | "subscribe", "exp": 1735689600}

``exp`` is required. A publisher's token allows publishing into its room only; a
subscriber's token allows subscribing to its room only. Tokens travel in the
``Authorization: Bearer <token>`` header or, for browsers (which cannot set headers on
a WebSocket), the ``token`` query parameter.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass

import jwt

from lipstream.config import AuthConfig


class Role(enum.Enum):
    PUBLISH = "publish"
    SUBSCRIBE = "subscribe"


@dataclass(frozen=True, slots=True)
class Refusal:
    """Why a connection is refused: HTTP status, error code, a message safe to send."""

    status: int
    code: str
    message: str


def make_token(secret: str, room: str, role: Role | str, ttl_s: float = 3600.0) -> str:
    """A signed token for ``room`` and ``role`` expiring in ``ttl_s`` seconds."""
    r = Role(role).value
    return jwt.encode({"room": room, "role": r, "exp": int(time.time() + ttl_s)}, secret, "HS256")


def check(
    cfg: AuthConfig,
    *,
    origin: str | None,
    token: str | None,
    room: str | None,
    role: Role,
) -> Refusal | None:
    """``None`` if the connection may go on, else the :class:`Refusal` to answer with."""
    if cfg.origins and origin is not None and origin not in cfg.origins:
        # Browsers always send Origin; non-browser clients may omit it (and can fake it
        # anyway), so a missing Origin is left to the token check.
        return Refusal(403, "forbidden", f"Origin {origin[:80]!r} is not allowed")
    if cfg.secret is None:
        return None
    if not token:
        return Refusal(401, "unauthorized", "a token is required")
    try:
        claims = jwt.decode(
            token,
            cfg.secret,
            algorithms=["HS256"],
            options={"require": ["exp", "room", "role"]},
            leeway=cfg.leeway_s,
        )
    except jwt.ExpiredSignatureError:
        return Refusal(401, "unauthorized", "token expired")
    except jwt.InvalidTokenError:
        # PyJWT's messages are safe, but "invalid" is all a client needs to know.
        return Refusal(401, "unauthorized", "invalid token")
    if claims.get("role") != role.value:
        return Refusal(403, "forbidden", f"token role does not allow {role.value}")
    if room is None or claims.get("room") != room:
        return Refusal(403, "forbidden", "token is for another room")
    return None
