"""The service configuration: one frozen, validated object, and the only reader of the environment.

Sources, later ones win: defaults < TOML file (``--config FILE`` or ``LIPSTREAM_CONFIG``)
< environment (``LIPSTREAM_<GROUP>_<FIELD>``, e.g. ``LIPSTREAM_SERVER_PORT=9000``,
``LIPSTREAM_LIMITS_MAX_SESSIONS=50``, ``LIPSTREAM_AUTH_SECRET=...``,
``LIPSTREAM_BROKER_URL=redis://host:6379/0``) < command-line flags.

The TOML file has one table per group::

    [server]
    host = "0.0.0.0"
    port = 8765
    [limits]
    max_sessions = 500
    [auth]
    secret = "..."             # turns auth on
    origins = ["https://studio.example"]
    [broker]
    url = "redis://redis:6379/0"

Every value is checked when the config is built; a bad one raises :class:`ConfigError`
naming it (``limits.max_sessions=-1 must be >= 1``).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Final, get_type_hints

from lipstream.core.errors import LipstreamError
from lipstream.core.protocol import DEFAULT_LIMITS
from lipstream.core.protocol import Limits as ProtocolLimits

ENV_PREFIX: Final = "LIPSTREAM_"


#: Shortest ``auth.secret``, in UTF-8 bytes: an HS256 key must be at least as long as the
#: hash (RFC 7518 §3.2, 256 bits); PyJWT warns (InsecureKeyLengthWarning) below it.
MIN_SECRET_BYTES: Final = 32

#: Values of ``server.event_loop``.
EVENT_LOOPS: Final = ("auto", "asyncio", "uvloop")


class ConfigError(LipstreamError, ValueError):
    """A configuration value is invalid; the message names it."""


@dataclass(frozen=True, slots=True)
class ServerConfig:
    # Network
    host: str = "127.0.0.1"  #: loopback by default; "0.0.0.0" in containers
    port: int = 8765
    workers: int = 1  #: processes sharing the port (SO_REUSEPORT); >1 wants a redis broker
    # Timeouts
    drain_timeout_s: float = 10.0  #: SIGTERM: time to flush sessions before closing
    #: from a connection's opening: its WebSocket handshake, or a whole HTTP exchange (a
    #: /v1/analyze body, analysis and response together; PROTOCOL.md §HTTP)
    http_timeout_s: float = 30.0
    # Static files: served at / from this directory (default: the package's static/, if any)
    static_dir: str | None = None
    log_level: str = "info"
    #: one analysis step per event-loop iteration for every session with audio waiting
    #: (lipstream.server.batching); false: each message analysed on its own
    batch_analysis: bool = True
    #: how long a step waits for more sessions' audio (0: only what arrived together)
    batch_window_ms: float = 0.0
    #: addresses or networks (CIDR) of reverse proxies whose ``X-Forwarded-For`` /
    #: ``Forwarded`` header names the client for the per-address limit; empty (the
    #: default): the TCP peer is the client and those headers are ignored
    trusted_proxies: tuple[str, ...] = ()
    #: event loop: "uvloop" (needs the ``uvloop`` extra), "asyncio", or "auto" (uvloop
    #: when it is installed; it halves the cost of the sockets and timers per message)
    event_loop: str = "auto"


@dataclass(frozen=True, slots=True)
class LimitsConfig:
    # WebSocket messages (defaults: the protocol's, lipstream.core.protocol.limits)
    max_control_bytes: int = DEFAULT_LIMITS.max_control_bytes  #: one JSON text message
    max_audio_bytes: int = DEFAULT_LIMITS.max_audio_bytes  #: one binary audio message
    # Sessions (per worker process)
    max_sessions: int = 256  #: publishers and subscribers together
    max_sessions_per_client: int = 32  #: per client IP address
    max_session_s: float = DEFAULT_LIMITS.max_session_s  #: audio seconds one publisher may send
    idle_timeout_s: float = 30.0  #: publisher: nothing received for this long → closed
    # Real-time policing of live audio (a token bucket in samples): a publisher may be at
    # most ``realtime_burst_s`` ahead of ``realtime_ratio`` × wall clock; beyond that the
    # server stops reading (throttles) until the clock catches up.
    realtime_ratio: float = 1.25
    realtime_burst_s: float = 5.0
    # Queues
    #: messages buffered per subscriber; beyond that, the oldest are dropped once they
    #: have waited ``subscriber_max_lag_s`` (a subscriber that keeps up loses nothing)
    subscriber_queue: int = 256
    subscriber_max_lag_s: float = 2.0
    ws_max_queue: int = 16  #: incoming messages buffered per connection (websockets max_queue)
    ws_write_limit: int = 1 << 16  #: outgoing bytes buffered before send() waits
    # HTTP
    max_analyze_bytes: int = 64 << 20  #: POST /v1/analyze body (64 MiB ≈ 35 min 16 kHz s16le)
    #: analyses (bodies being received or analysed) at once; counted when the headers
    #: arrive, before any body byte is read; others get 503
    max_analyze_concurrent: int = 4
    # Messages per publisher session (a token bucket, besides the real-time gate on
    # audio): on average at most ``max_messages_per_s``, in bursts of ``message_burst``;
    # beyond that the session ends with ``rate_limited``.
    max_messages_per_s: float = 500.0
    message_burst: float = 2000.0

    def protocol_limits(self) -> ProtocolLimits:
        return ProtocolLimits(
            max_control_bytes=self.max_control_bytes,
            max_audio_bytes=self.max_audio_bytes,
            max_session_s=self.max_session_s,
        )


@dataclass(frozen=True, slots=True)
class AuthConfig:
    secret: str | None = None  #: HS256 key (≥ 32 bytes); setting it turns token auth on
    origins: tuple[str, ...] = ()  #: allowed Origin headers for WebSockets; empty = any
    leeway_s: float = 5.0  #: clock skew tolerated on token expiry
    #: if set, ``GET /metrics`` needs ``Authorization: Bearer <metrics_token>``
    metrics_token: str | None = None

    @property
    def enabled(self) -> bool:
        return self.secret is not None


@dataclass(frozen=True, slots=True)
class BrokerConfig:
    url: str = "memory"  #: "memory" or redis://host:port/db
    channel_prefix: str = "lipstream:room:"
    reconnect_max_s: float = 5.0  #: cap of the reconnect back-off

    @property
    def kind(self) -> str:
        return "memory" if self.url == "memory" else "redis"


@dataclass(frozen=True, slots=True)
class Config:
    server: ServerConfig = field(default_factory=ServerConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    auth: AuthConfig = field(default_factory=AuthConfig)
    broker: BrokerConfig = field(default_factory=BrokerConfig)

    def __post_init__(self) -> None:
        _validate(self)

    def with_(self, **groups: Mapping[str, Any]) -> Config:
        """A copy with some fields changed: ``cfg.with_(server={"port": 0})``."""
        return _build(self, groups, source="override")

    def static_path(self) -> Path | None:
        """Directory served at ``/``, if it exists."""
        p = (
            Path(self.server.static_dir)
            if self.server.static_dir
            else Path(__file__).parent / "static"
        )
        return p if p.is_dir() else None


_GROUPS: Final = ("server", "limits", "auth", "broker")


def _validate(c: Config) -> None:
    def need(ok: bool, name: str, value: object, rule: str) -> None:
        if not ok:
            raise ConfigError(f"{name}={value!r} {rule}")

    s, lim, a, b = c.server, c.limits, c.auth, c.broker
    need(bool(s.host), "server.host", s.host, "must not be empty")
    need(
        math.isfinite(s.batch_window_ms) and 0 <= s.batch_window_ms <= 50,
        "server.batch_window_ms",
        s.batch_window_ms,
        "must be in [0, 50]",
    )
    need(0 <= s.port <= 65535, "server.port", s.port, "must be in 0..65535")
    need(
        s.event_loop in EVENT_LOOPS,
        "server.event_loop",
        s.event_loop,
        f"not in {EVENT_LOOPS}",
    )
    need(1 <= s.workers <= 64, "server.workers", s.workers, "must be in 1..64")
    for name in ("drain_timeout_s", "http_timeout_s"):
        v = getattr(s, name)
        need(math.isfinite(v) and 0 < v <= 3600, f"server.{name}", v, "must be in (0, 3600]")
    need(
        s.log_level in ("debug", "info", "warning", "error"),
        "server.log_level",
        s.log_level,
        "not in ('debug', 'info', 'warning', 'error')",
    )
    for f in fields(LimitsConfig):
        v = getattr(lim, f.name)
        need(
            isinstance(v, (int, float)) and math.isfinite(v) and v > 0,
            f"limits.{f.name}",
            v,
            "must be > 0",
        )
    need(lim.realtime_ratio >= 1.0, "limits.realtime_ratio", lim.realtime_ratio, "must be >= 1")
    try:
        lim.protocol_limits()
    except ValueError as exc:
        raise ConfigError(f"limits: {exc}") from None
    if a.secret is not None:
        need(
            len(a.secret.encode("utf-8")) >= MIN_SECRET_BYTES,
            "auth.secret",
            "<hidden>",
            f"must be at least {MIN_SECRET_BYTES} bytes (HS256 keys: RFC 7518 §3.2)",
        )
    need(a.leeway_s >= 0, "auth.leeway_s", a.leeway_s, "must be >= 0")
    if a.metrics_token is not None:
        need(
            len(a.metrics_token) >= 16,
            "auth.metrics_token",
            "<hidden>",
            "must be at least 16 characters",
        )
    for net in s.trusted_proxies:
        try:
            ipaddress.ip_network(net, strict=False)
        except ValueError:
            need(False, "server.trusted_proxies", net, "is not an IP address or network")
    need(
        b.url == "memory" or b.url.startswith(("redis://", "rediss://", "unix://")),
        "broker.url",
        b.url,
        "must be 'memory' or a redis:// / rediss:// / unix:// URL",
    )
    need(b.reconnect_max_s > 0, "broker.reconnect_max_s", b.reconnect_max_s, "must be > 0")


def _coerce(group: str, name: str, typ: Any, raw: Any, source: str) -> Any:
    """A raw value (TOML value or environment string) → the field's type."""
    label = f"{group}.{name}"
    text = isinstance(raw, str)
    try:
        if typ is bool:
            if isinstance(raw, bool):
                return raw
            if text and raw.lower() in ("1", "true", "yes", "on"):
                return True
            if text and raw.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if typ is int:
            if isinstance(raw, bool):
                raise ValueError
            if isinstance(raw, int):
                return raw
            if text:
                return int(raw)
            raise ValueError
        if typ is float:
            if isinstance(raw, bool):
                raise ValueError
            if isinstance(raw, (int, float)):
                return float(raw)
            if text:
                return float(raw)
            raise ValueError
        if typ in (str, str | None):
            if raw is None or (text and typ == (str | None) and raw == ""):
                if typ is str:
                    raise ValueError
                return None
            if not isinstance(raw, str):
                raise ValueError
            return raw
        if typ == tuple[str, ...]:
            if text:
                return tuple(x.strip() for x in raw.split(",") if x.strip())
            if isinstance(raw, list | tuple) and all(isinstance(x, str) for x in raw):
                return tuple(raw)
            raise ValueError
    except ValueError:
        shown = "<hidden>" if name in ("secret", "metrics_token") else repr(raw)
        raise ConfigError(f"{label}={shown} (from {source}) is not a valid {typ}") from None
    raise AssertionError(f"unhandled config type {typ!r} for {label}")  # our bug


def _build(base: Config, groups: Mapping[str, Mapping[str, Any]], source: str) -> Config:
    changes: dict[str, Any] = {}
    for g, values in groups.items():
        if g not in _GROUPS:
            raise ConfigError(f"unknown config group {g!r} (from {source}); known: {_GROUPS}")
        current = getattr(base, g)
        hints = get_type_hints(type(current))
        known = {f.name for f in fields(current)}
        upd: dict[str, Any] = {}
        for k, raw in values.items():
            if k not in known:
                raise ConfigError(
                    f"unknown setting {g}.{k} (from {source}); known: {sorted(known)}"
                )
            upd[k] = _coerce(g, k, hints[k], raw, source)
        changes[g] = replace(current, **upd)
    return replace(base, **changes)


def from_env(env: Mapping[str, str]) -> dict[str, dict[str, str]]:
    """``LIPSTREAM_<GROUP>_<FIELD>`` variables → {group: {field: raw string}}.

    Unknown ``LIPSTREAM_`` names are an error (a typo must not silently do nothing),
    except ``LIPSTREAM_CONFIG`` (the file path).
    """
    out: dict[str, dict[str, str]] = {}
    for key, raw in env.items():
        if not key.startswith(ENV_PREFIX) or key == ENV_PREFIX + "CONFIG":
            continue
        rest = key[len(ENV_PREFIX) :].lower()
        group, _, name = rest.partition("_")
        if group not in _GROUPS or not name:
            raise ConfigError(
                f"unknown environment variable {key}; expected {ENV_PREFIX}<GROUP>_<FIELD> "
                f"with GROUP in {[g.upper() for g in _GROUPS]}"
            )
        out.setdefault(group, {})[name] = raw
    return out


def load(
    *,
    file: str | os.PathLike[str] | None = None,
    env: Mapping[str, str] | None = None,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
) -> Config:
    """Build the config: defaults < ``file`` < ``env`` < ``overrides`` (CLI flags).

    Args:
        file: TOML file; ``None`` uses ``LIPSTREAM_CONFIG`` from ``env`` if set.
        env: the environment; ``None`` reads ``os.environ`` (the only place that does).
        overrides: {group: {field: value}} from the command line; ``None`` values ignored.
    """
    environ: Mapping[str, str] = os.environ if env is None else env
    cfg = Config()
    path = file if file is not None else environ.get(ENV_PREFIX + "CONFIG") or None
    if path is not None:
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except OSError as exc:
            raise ConfigError(f"config file {str(path)!r}: {exc.strerror}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {str(path)!r}: {exc}") from None
        for g, values in data.items():
            if not isinstance(values, dict):
                raise ConfigError(f"config file {str(path)!r}: [{g}] must be a table")
        cfg = _build(cfg, data, source=str(path))
    cfg = _build(cfg, from_env(environ), source="environment")
    if overrides:
        cleaned = {
            g: {k: v for k, v in vals.items() if v is not None} for g, vals in overrides.items()
        }
        cfg = _build(cfg, cleaned, source="command line")
    return cfg


def describe(cfg: Config) -> dict[str, Any]:
    """The config as a dict with the secret hidden (for logs and ``/readyz``)."""
    d = dataclasses.asdict(cfg)
    for key in ("secret", "metrics_token"):
        if d["auth"][key] is not None:
            d["auth"][key] = "<hidden>"
    return d
