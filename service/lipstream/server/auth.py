"""Optional access control: HS256 tokens naming a room and a role, and an Origin allow-list.

A token is a JWT (HS256, ``auth.secret``) with claims::

    {"room": "stage-1", "role": "publish" | "subscribe", "exp": 1735689600}

``exp`` is required; ``exp``, ``nbf`` and ``iat`` must be JSON numbers (PyJWT alone
takes digit strings too). A publisher's token allows publishing into its room only; a
subscriber's token allows subscribing to its room only. ``POST /v1/analyze`` takes a
token of role ``analyze`` or ``publish`` (any room: it publishes nowhere). Tokens travel
in the ``Authorization: Bearer <token>`` header or, for browsers (which cannot set
headers on a WebSocket), the ``token`` query parameter.

``GET /metrics`` is separate: if ``auth.metrics_token`` is set, it needs
``Authorization: Bearer <metrics_token>`` (a static secret, as Prometheus'
``authorization`` scrape setting sends).
"""

from __future__ import annotations

import enum
import hmac
import ipaddress
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

from lipstream.config import AuthConfig


class Role(enum.Enum):
    PUBLISH = "publish"
    SUBSCRIBE = "subscribe"
    ANALYZE = "analyze"


#: Registered claims that are times: JSON numbers only (RFC 7519 §2 "NumericDate").
TIME_CLAIMS = ("exp", "nbf", "iat")


@dataclass(frozen=True, slots=True)
class Refusal:
    """Why a connection is refused: HTTP status, error code, a message safe to send."""

    status: int
    code: str
    message: str


def make_token(secret: str, room: str, role: Role | str, ttl_s: float = 3600.0) -> str:
    """A signed token for ``room`` and ``role`` expiring in ``ttl_s`` seconds."""
    import jwt  # (PyJWT: only where tokens are made or checked)

    r = Role(role).value
    return jwt.encode({"room": room, "role": r, "exp": int(time.time() + ttl_s)}, secret, "HS256")


#: Room names: short, and safe as Redis channel suffixes and in logs.
ROOM_RE: Final = re.compile(r"[A-Za-z0-9_.:\-]{1,64}")


def bearer(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header, if that is what it is."""
    if authorization and authorization.lower().startswith("bearer "):
        return authorization[7:].strip()
    return None


def _claims(cfg: AuthConfig, token: str | None) -> dict[str, object] | Refusal:
    """The verified claims of ``token``, or why it is refused (auth is on)."""
    assert cfg.secret is not None
    if not token:
        return Refusal(401, "unauthorized", "a token is required")
    import jwt  # (the server imports it after listening when auth is on: app.later_modules)

    try:
        claims: dict[str, object] = jwt.decode(
            token,
            cfg.secret,
            algorithms=["HS256"],
            options={"require": ["exp", "role"]},
            leeway=cfg.leeway_s,
        )
    except jwt.ExpiredSignatureError:
        return Refusal(401, "unauthorized", "token expired")
    except jwt.InvalidTokenError:
        # PyJWT's messages are safe, but "invalid" is all a client needs to know.
        return Refusal(401, "unauthorized", "invalid token")
    for name in TIME_CLAIMS:
        v = claims.get(name)
        if name in claims and (isinstance(v, bool) or not isinstance(v, (int, float))):
            return Refusal(401, "unauthorized", f"token claim {name!r} must be a number")
    return claims


def _origin(cfg: AuthConfig, origin: str | None) -> Refusal | None:
    if cfg.origins and origin is not None and origin not in cfg.origins:
        # Browsers always send Origin; non-browser clients may omit it (and can fake it
        # anyway), so a missing Origin is left to the token check.
        return Refusal(403, "forbidden", f"Origin {origin[:80]!r} is not allowed")
    return None


def _admit(cfg: AuthConfig, origin: str | None, token: str | None) -> dict[str, object] | Refusal:
    """The Origin check, then (auth on) the token's verified claims; ``{}`` if auth is off."""
    refused = _origin(cfg, origin)
    if refused is not None:
        return refused
    return {} if cfg.secret is None else _claims(cfg, token)


def check(
    cfg: AuthConfig,
    *,
    origin: str | None,
    token: str | None,
    room: str | None,
    role: Role,
) -> Refusal | None:
    """``None`` if the connection may go on, else the :class:`Refusal` to answer with."""
    claims = _admit(cfg, origin, token)
    if isinstance(claims, Refusal) or cfg.secret is None:
        return claims if isinstance(claims, Refusal) else None
    if claims.get("role") != role.value:
        return Refusal(403, "forbidden", f"token role does not allow {role.value}")
    if "room" not in claims:
        return Refusal(401, "unauthorized", "invalid token")
    if room is None or claims.get("room") != room:
        return Refusal(403, "forbidden", "token is for another room")
    return None


def check_analyze(cfg: AuthConfig, *, origin: str | None, token: str | None) -> Refusal | None:
    """As :func:`check`, for ``POST /v1/analyze``: role ``analyze`` or ``publish``."""
    claims = _admit(cfg, origin, token)
    if isinstance(claims, Refusal) or cfg.secret is None:
        return claims if isinstance(claims, Refusal) else None
    if claims.get("role") not in (Role.ANALYZE.value, Role.PUBLISH.value):
        return Refusal(403, "forbidden", "token role does not allow analyze")
    return None


def check_metrics(cfg: AuthConfig, authorization: str | None) -> Refusal | None:
    """``GET /metrics``: None if ``auth.metrics_token`` is unset or was sent."""
    if cfg.metrics_token is None:
        return None
    sent = bearer(authorization)
    if sent is None:
        return Refusal(401, "unauthorized", "metrics need Authorization: Bearer <metrics_token>")
    if not hmac.compare_digest(sent.encode(), cfg.metrics_token.encode()):
        return Refusal(403, "forbidden", "wrong metrics token")
    return None


# --- the client's address behind trusted reverse proxies --------------------------------

IPNetwork = ipaddress.IPv4Network | ipaddress.IPv6Network


def trusted_networks(entries: Sequence[str]) -> tuple[IPNetwork, ...]:
    """``server.trusted_proxies`` (addresses or CIDR networks) → networks."""
    return tuple(ipaddress.ip_network(e, strict=False) for e in entries)


def _parse_ip(text: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    t = text.strip().strip('"')
    if t.startswith("["):  # Forwarded: "[2001:db8::1]:4711"
        t = t[1 : t.find("]")] if "]" in t else ""
    elif t.count(":") == 1:  # "192.0.2.1:4711"
        t = t.split(":", 1)[0]
    try:
        return ipaddress.ip_address(t)
    except ValueError:
        return None


def _forwarded_for(headers: Sequence[tuple[str, str]]) -> list[str]:
    """The hops named by ``Forwarded`` (RFC 7239 ``for=``), else by ``X-Forwarded-For``,
    client first."""
    fwd = [v for k, v in headers if k.lower() == "forwarded"]
    if fwd:
        hops = []
        for element in ",".join(fwd).split(","):
            pairs = (p.split("=", 1) for p in element.split(";") if "=" in p)
            hops += [v for k, v in pairs if k.strip().lower() == "for"]
        return hops
    xff = [v for k, v in headers if k.lower() == "x-forwarded-for"]
    return [h for h in ",".join(xff).split(",") if h.strip()]


def client_address(
    peer: str, headers: Sequence[tuple[str, str]], trusted: Sequence[IPNetwork]
) -> str:
    """The address the per-address session limit counts.

    The TCP peer, unless it is one of the ``trusted`` proxies: then the proxies' own
    ``Forwarded`` / ``X-Forwarded-For`` chain is walked from the right (the hop the
    nearest proxy saw), skipping further trusted proxies, to the first address that
    is not one; a hop that is not an address stops the walk at the proxy that wrote it.
    Without trusted proxies (the default) the headers are ignored: anyone can send them.
    """
    ip = _parse_ip(peer)
    if not trusted or ip is None or not any(ip in n for n in trusted):
        return peer
    current = peer
    for hop in reversed(_forwarded_for(headers)):
        hop_ip = _parse_ip(hop)
        if hop_ip is None:
            return current
        current = str(hop_ip)
        if not any(hop_ip in n for n in trusted):
            return current
    return current
