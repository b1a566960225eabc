"""The lipstream wire protocol, sans-I/O: messages, codecs, limits, and the publisher state machine.

``PROTOCOL.md`` at the repository root is the specification; this module is its code.
Section names in comments (``§Start``) refer to that file.

Theory of operation
-------------------
A publisher connection is a :class:`PublishProtocol`. The I/O layer feeds it every
WebSocket message it receives (``receive(data)``, ``bytes`` for binary frames, ``str``
for text frames) and gets back a list of :class:`ServerMessage` to send, in order.
When the last message returned is an :class:`Error` or an :class:`Ended`, the I/O
layer sends it and closes the WebSocket with ``close_code(message)``. Nothing here
raises on bad client input: a client mistake becomes an :class:`Error` message and the
sticky ``FAILED`` state (h11's rule, websockets' ``fail()``); API misuse by the server
code (feeding a closed protocol) raises :class:`InvalidState`.

States (one place owns the transitions: :meth:`PublishProtocol._transition`)::

    AWAIT_START --start--> STREAMING --end / finish()--> ENDED
         |                     |
         +------ bad input ----+----> FAILED  (sticky)

Time is integer samples: every :class:`Mouth` carries the sample position it
describes (``sample``, at the session's input rate) besides ``frame`` and ``time``.

Decoding is total: :func:`decode_client` and :func:`decode_server` turn *any* bytes or
text into either a message or a :class:`ProtocolError` whose message names the bad
value (repr truncated to :data:`MAX_ECHO` characters so that clients cannot make us
echo megabytes).
"""

from __future__ import annotations

import enum
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, Final, Protocol, TypeAlias, runtime_checkable

import msgpack
import numpy as np
import numpy.typing as npt

from lipstream.core import sets
from lipstream.core.errors import InvalidInput, LipstreamError
from lipstream.core.formants import FrameFeatures
from lipstream.core.frames import Frame
from lipstream.core.params import Params

#: Protocol version spoken by this module (``v`` in ``start`` and ``started``).
PROTOCOL_VERSION: Final = 1
SUPPORTED_VERSIONS: Final[tuple[int, ...]] = (1,)
ENCODINGS: Final[tuple[str, ...]] = ("s16le", "f32le")
#: Bytes per sample of each encoding (§Audio).
SAMPLE_WIDTH: Final[Mapping[str, int]] = {"s16le": 2, "f32le": 4}
#: Encodings of mouth-state messages (§Formats). Control messages are always JSON text.
FORMATS: Final[tuple[str, ...]] = ("msgpack", "json")
#: Per-frame outputs a client may ask for; ``frame``, ``sample``, ``time`` are always sent.
OUTPUTS: Final[tuple[str, ...]] = sets.OUTPUTS
DEFAULT_OUTPUTS: Final[tuple[str, ...]] = OUTPUTS
#: Longest repr of a client value quoted back in an error message.
MAX_ECHO: Final = 60
#: Fields of :class:`~lipstream.core.params.Params` that are top-level ``start`` fields,
#: hence not tuning.
_TOP_LEVEL_PARAMS: Final = ("sample_rate", "fps", "gender", "filter", "lookahead_ms")
#: Names ``start.tuning`` (and ``POST /v1/analyze`` query parameters) may set: every
#: :class:`Params` field but the top-level ones, taken from Params itself so that a new
#: engine setting is tunable without a protocol change (§Start, ``tuning``).
TUNING_FIELDS: Final[tuple[str, ...]] = tuple(
    f.name for f in fields(Params) if f.name not in _TOP_LEVEL_PARAMS
)
#: Most keys one ``tuning`` object may hold (there are fewer tunable fields than this).
MAX_TUNING_KEYS: Final = 32
#: A tuning value: a JSON scalar (the engine checks the type and range of each).
TuningValue: TypeAlias = bool | int | float | str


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


# --- limits ------------------------------------------------------------------------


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


# --- messages ------------------------------------------------------------------------
# Frozen dataclasses, validated on the way in by the decoders (h11 / wsproto events).


@dataclass(frozen=True, slots=True)
class Start:
    """Client → server, JSON: open a session (§Start)."""

    sample_rate: int
    encoding: str = "s16le"
    fps: int = 24
    lookahead_ms: float | None = None
    gender: str = "auto"
    filter: str = "streaming"
    outputs: tuple[str, ...] = DEFAULT_OUTPUTS
    format: str = "msgpack"
    #: Further engine settings (names from :data:`TUNING_FIELDS`), checked by the engine.
    tuning: Mapping[str, TuningValue] = field(default_factory=dict)
    #: Send the frames decided by one audio message as one ``mouths`` message (§Mouths).
    mouths: bool = False
    v: int = PROTOCOL_VERSION

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "type": "start",
            "v": self.v,
            "sample_rate": self.sample_rate,
            "encoding": self.encoding,
            "fps": self.fps,
            "lookahead_ms": self.lookahead_ms,
            "gender": self.gender,
            "filter": self.filter,
            "outputs": list(self.outputs),
            "format": self.format,
        }
        # Only when set, so that a client without tuning speaks to any v1 server.
        if self.tuning:
            d["tuning"] = dict(self.tuning)
        if self.mouths:  # likewise
            d["mouths"] = True
        return d


@dataclass(frozen=True, slots=True)
class End:
    """Client → server, JSON: no more audio; flush and finish (§End)."""

    def to_dict(self) -> dict[str, Any]:
        return {"type": "end"}


@dataclass(frozen=True, slots=True)
class Audio:
    """Client → server, binary: PCM samples in the session's encoding (§Audio)."""

    data: bytes


ClientMessage: TypeAlias = Start | End | Audio


@dataclass(frozen=True, slots=True)
class Started:
    """Server → client, JSON: the session is open; its settings and latency (§Started)."""

    session: str
    #: Algorithmic latency: audio needed after a frame's instant before it is sent.
    #: ``None`` for the offline filters, which send every frame after ``end``.
    latency_ms: float | None
    latency_samples: int | None
    sample_rate: int
    encoding: str
    fps: int
    lookahead_ms: float | None
    gender: str
    filter: str
    outputs: tuple[str, ...]
    format: str
    room: str | None = None
    #: The engine settings in effect: every :data:`TUNING_FIELDS` value, defaults included
    #: (``None``: not sent, as by servers before this field was added).
    tuning: Mapping[str, TuningValue] | None = None
    #: Index of the server process serving this connection (``None``: not sent).
    worker: int | None = None
    #: ``True`` when frames come as ``mouths`` messages (sent only then).
    mouths: bool = False
    v: int = PROTOCOL_VERSION

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "type": "started",
            "v": self.v,
            "session": self.session,
            "latency_ms": self.latency_ms,
            "latency_samples": self.latency_samples,
            "sample_rate": self.sample_rate,
            "encoding": self.encoding,
            "fps": self.fps,
            "lookahead_ms": self.lookahead_ms,
            "gender": self.gender,
            "filter": self.filter,
            "outputs": list(self.outputs),
            "format": self.format,
            "room": self.room,
        }
        if self.tuning is not None:
            d["tuning"] = dict(self.tuning)
        if self.worker is not None:
            d["worker"] = self.worker
        if self.mouths:
            d["mouths"] = True
        return d


@dataclass(frozen=True, slots=True)
class Mouth:
    """Server → client, msgpack or JSON: one frame of mouth state (§Mouth).

    ``fields`` holds the requested outputs (``key``, ``lip_height``, ``viseme``, ...).
    ``frame_dict()`` is exactly the frame object of ``lipstream analyze`` JSON.
    ``wire`` caches the encoded message by format (:func:`encode`): one frame is
    encoded once, however many connections (the publisher, every subscriber) send it.
    """

    session: str
    frame: int
    sample: int
    time: float
    fields: Mapping[str, Any] = field(default_factory=dict)
    wire: dict[str, str | bytes] = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def from_frame(cls, session: str, frame: Frame, outputs: Sequence[str]) -> Mouth:
        d = frame.to_dict()
        extra = {k: v for k, v in d.items() if k not in _MOUTH_CLOCK and k in outputs}
        return cls(session, d["frame"], d["sample"], d["time"], extra)

    def frame_dict(self) -> dict[str, Any]:
        return {"frame": self.frame, "time": self.time, "sample": self.sample, **self.fields}

    def to_dict(self) -> dict[str, Any]:
        return {"type": "mouth", "session": self.session, **self.frame_dict()}


_MOUTH_CLOCK: Final = ("frame", "sample", "time")


@dataclass(frozen=True, slots=True)
class Mouths:
    """Server → publisher, msgpack or JSON: every frame one audio message decided (§Mouths).

    Sent instead of one :class:`Mouth` per frame when ``start.mouths`` is true; never
    empty. ``frames`` are :class:`Mouth` messages of this session, in order.
    """

    session: str
    frames: tuple[Mouth, ...]

    def to_dict(self) -> dict[str, Any]:
        return {
            "type": "mouths",
            "session": self.session,
            "frames": [m.frame_dict() for m in self.frames],
        }


@dataclass(frozen=True, slots=True)
class Dropped:
    """Server → subscriber, JSON: ``count`` mouth messages were dropped just before the next one.

    Sent in-band, in order, when a subscriber's queue overflowed (oldest dropped first).
    ``total`` counts every drop of this subscription so far.
    """

    count: int
    total: int

    def to_dict(self) -> dict[str, Any]:
        return {"type": "dropped", "count": self.count, "total": self.total}


class EndReason(enum.Enum):
    END = "end"  #: the client sent ``end``
    SHUTDOWN = "shutdown"  #: the server is shutting down (close code 1001)
    DISCONNECT = "disconnect"  #: the publisher went away (relayed to subscribers only)


@dataclass(frozen=True, slots=True)
class Ended:
    """Server → client, JSON: the session is over; every frame has been sent (§Ended)."""

    session: str
    frames: int
    samples: int
    reason: str = EndReason.END.value

    def to_dict(self) -> dict[str, Any]:
        return {
            "type": "ended",
            "session": self.session,
            "frames": self.frames,
            "samples": self.samples,
            "reason": self.reason,
        }


@dataclass(frozen=True, slots=True)
class Error:
    """Server → client, JSON: the last message before the close (§Errors)."""

    code: ErrorCode
    message: str

    def to_dict(self) -> dict[str, Any]:
        return {"type": "error", "code": self.code.value, "message": self.message}


@dataclass(frozen=True, slots=True)
class Subscribed:
    """Server → subscriber, JSON: the subscription is open (§Subscribe)."""

    room: str
    format: str
    #: Index of the server process serving this subscription (``None``: not sent).
    worker: int | None = None
    v: int = PROTOCOL_VERSION

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "type": "subscribed",
            "v": self.v,
            "room": self.room,
            "format": self.format,
        }
        if self.worker is not None:
            d["worker"] = self.worker
        return d


ServerMessage: TypeAlias = Started | Mouth | Mouths | Dropped | Ended | Error | Subscribed


def close_code(message: ServerMessage, *, shutting_down: bool = False) -> int:
    """WebSocket close code that follows ``message`` when it is the last one sent."""
    if isinstance(message, Error):
        return CLOSE_CODES[message.code]
    return CLOSE_GOING_AWAY if shutting_down else CLOSE_NORMAL


# --- codecs --------------------------------------------------------------------------


def _reject_constant(name: str) -> Any:
    raise ProtocolError(ErrorCode.MALFORMED, f"non-finite number {name} is not allowed")


def _json_loads(text: str) -> Any:
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except ProtocolError:
        raise
    except (ValueError, RecursionError) as exc:
        # json's messages quote positions, not content: safe to pass on.
        raise ProtocolError(ErrorCode.MALFORMED, f"not valid JSON ({exc})") from None


def encode_json(message: ServerMessage | Start | End) -> str:
    """Compact JSON text of a message (always valid JSON: no NaN, no Infinity)."""
    return json.dumps(message.to_dict(), separators=(",", ":"), allow_nan=False)


def encode_msgpack(message: ServerMessage) -> bytes:
    """msgpack map of a message; the same keys and values as its JSON form."""
    out: bytes = msgpack.packb(message.to_dict(), use_bin_type=True)
    return out


def encode(message: ServerMessage, fmt: str) -> str | bytes:
    """Wire form of a server message: mouth states in ``fmt``; control messages as JSON text.

    A :class:`Mouth` is encoded once per format and kept in ``message.wire``, so the
    publisher and every subscriber of its room send the same bytes object.
    """
    if isinstance(message, Mouth):
        data = message.wire.get(fmt)
        if data is None:
            data = encode_msgpack(message) if fmt == "msgpack" else encode_json(message)
            message.wire[fmt] = data
        return data
    if isinstance(message, Mouths) and fmt == "msgpack":
        return encode_msgpack(message)
    return encode_json(message)


def _get(d: Mapping[str, Any], key: str, kind: str, default: Any = ..., *, what: str) -> Any:
    """Field ``key`` of ``d`` checked against ``kind``; ProtocolError naming it otherwise."""
    if key not in d:
        if default is ...:
            raise ProtocolError(ErrorCode.MALFORMED, f"{what} message needs field {key!r}")
        return default
    v = d[key]
    ok = {
        "int": isinstance(v, int) and not isinstance(v, bool),
        "str": isinstance(v, str),
        "num": isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
        "num?": v is None
        or (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)),
        "str?": v is None or isinstance(v, str),
        "int?": v is None or (isinstance(v, int) and not isinstance(v, bool)),
        "strs": isinstance(v, list) and all(isinstance(x, str) for x in v),
        "bool": isinstance(v, bool),
        "list": isinstance(v, list),
    }[kind]
    if not ok:
        want = {
            "int": "an integer",
            "str": "a string",
            "num": "a finite number",
            "num?": "a finite number or null",
            "str?": "a string or null",
            "int?": "an integer or null",
            "strs": "a list of strings",
            "bool": "true or false",
            "list": "a list",
        }[kind]
        raise ProtocolError(ErrorCode.MALFORMED, f"{key}={echo(v)} must be {want}")
    return v


def _check_fields(d: Mapping[str, Any], allowed: Sequence[str], what: str) -> None:
    unknown = sorted(k for k in d if k not in allowed)
    if unknown:
        raise ProtocolError(
            ErrorCode.MALFORMED,
            f"unknown field(s) {echo(unknown)} in {what}; allowed: {list(allowed)}",
        )


def _choice(value: str, key: str, allowed: Sequence[str]) -> str:
    if value not in allowed:
        raise ProtocolError(ErrorCode.BAD_SETTINGS, f"{key}={echo(value)} not in {tuple(allowed)}")
    return value


_START_FIELDS: Final = (
    "type",
    "v",
    "sample_rate",
    "encoding",
    "fps",
    "lookahead_ms",
    "gender",
    "filter",
    "outputs",
    "format",
    "tuning",
    "mouths",
)


def _scalar(v: object) -> bool:
    """A JSON scalar a tuning value may be: bool, int, finite float or string (not null)."""
    if isinstance(v, float):
        return math.isfinite(v)
    return isinstance(v, (bool, int, str))


def check_tuning(obj: object, *, what: str = "start") -> dict[str, TuningValue]:
    """``tuning`` of a ``start`` → a dict; ProtocolError naming the bad key or value.

    Checks the shape here (an object of at most :data:`MAX_TUNING_KEYS` known names with
    scalar values); the engine checks each value's type and range when the session is
    built (``bad_settings`` too). Also used for the query parameters of ``/v1/analyze``.
    """
    if not isinstance(obj, dict):
        raise ProtocolError(ErrorCode.MALFORMED, f"tuning={echo(obj)} must be an object")
    if len(obj) > MAX_TUNING_KEYS:
        raise ProtocolError(
            ErrorCode.BAD_SETTINGS,
            f"tuning has {len(obj)} keys; at most MAX_TUNING_KEYS={MAX_TUNING_KEYS}",
        )
    for k, v in obj.items():
        if k in _TOP_LEVEL_PARAMS:
            raise ProtocolError(
                ErrorCode.BAD_SETTINGS, f"tuning may not set {k!r}; it is a field of {what}"
            )
        if k not in TUNING_FIELDS:
            raise ProtocolError(
                ErrorCode.BAD_SETTINGS,
                f"unknown tuning setting {echo(k)}; known: {list(TUNING_FIELDS)}",
            )
        if not _scalar(v):
            raise ProtocolError(
                ErrorCode.BAD_SETTINGS,
                f"tuning.{k}={echo(v)} must be a number, a string or true/false",
            )
    return dict(obj)


def parse_tuning_value(text: str) -> TuningValue:
    """Text of a tuning value (a query parameter, ``--set NAME=VALUE``) → its value.

    JSON scalars (``0.03``, ``9``, ``true``) become numbers and booleans; anything else
    stays the string it is (``eq5``), and the engine names it if it is wrong.
    """
    try:
        v = json.loads(text, parse_constant=lambda name: name)
    except (ValueError, RecursionError):
        return text
    return v if _scalar(v) else text


def _start_from(d: Mapping[str, Any]) -> Start:
    _check_fields(d, _START_FIELDS, "start")
    v = _get(d, "v", "int", what="start")
    if v not in SUPPORTED_VERSIONS:
        raise ProtocolError(
            ErrorCode.UNSUPPORTED_VERSION, f"v={echo(v)} not in {SUPPORTED_VERSIONS}"
        )
    outputs = tuple(_get(d, "outputs", "strs", list(DEFAULT_OUTPUTS), what="start"))
    for o in outputs:
        _choice(o, "outputs", OUTPUTS)
    la = _get(d, "lookahead_ms", "num?", None, what="start")
    return Start(
        sample_rate=_get(d, "sample_rate", "int", what="start"),
        encoding=_choice(_get(d, "encoding", "str", "s16le", what="start"), "encoding", ENCODINGS),
        fps=_get(d, "fps", "int", 24, what="start"),
        lookahead_ms=None if la is None else float(la),
        gender=_get(d, "gender", "str", "auto", what="start"),
        filter=_get(d, "filter", "str", "streaming", what="start"),
        outputs=outputs,
        format=_choice(_get(d, "format", "str", "msgpack", what="start"), "format", FORMATS),
        tuning=check_tuning(d["tuning"]) if "tuning" in d else {},
        mouths=_get(d, "mouths", "bool", False, what="start"),
        v=v,
    )


_CLIENT_TYPES: Final = ("start", "end")


def decode_client(
    data: bytes | bytearray | memoryview | str, limits: Limits = Limits()
) -> ClientMessage:
    """One client WebSocket message → a message, or raise :class:`ProtocolError`.

    Binary messages are :class:`Audio` (their samples are checked by the state machine,
    which knows the encoding); text messages are JSON control messages.
    """
    if isinstance(data, str):
        # Size in UTF-8 bytes, bounded before we parse anything.
        if (
            len(data) > limits.max_control_bytes
            or len(data.encode("utf-8", "surrogatepass")) > limits.max_control_bytes
        ):
            raise ProtocolError(
                ErrorCode.TOO_BIG,
                f"text message over max_control_bytes={limits.max_control_bytes}",
            )
        obj = _json_loads(data)
        if not isinstance(obj, dict):
            raise ProtocolError(
                ErrorCode.MALFORMED, f"message must be a JSON object, got {echo(obj)}"
            )
        t = obj.get("type")
        if not isinstance(t, str):
            raise ProtocolError(ErrorCode.MALFORMED, f"type={echo(t)} must be a string")
        if t == "start":
            return _start_from(obj)
        if t == "end":
            _check_fields(obj, ("type",), "end")
            return End()
        raise ProtocolError(ErrorCode.UNKNOWN_TYPE, f"type={echo(t)} not in {_CLIENT_TYPES}")
    if len(data) > limits.max_audio_bytes:
        raise ProtocolError(
            ErrorCode.TOO_BIG,
            f"audio message of {len(data)} bytes over max_audio_bytes={limits.max_audio_bytes}",
        )
    return Audio(bytes(data))


def check_audio(data: bytes, encoding: str) -> int:
    """Number of samples in ``data``; ProtocolError(BAD_AUDIO) if partial or non-finite."""
    width = SAMPLE_WIDTH[encoding]
    if len(data) % width:
        raise ProtocolError(
            ErrorCode.BAD_AUDIO,
            f"audio message of {len(data)} bytes is not a whole number of {encoding} samples "
            f"({width} bytes each)",
        )
    if encoding == "f32le" and data:
        x = np.frombuffer(data, dtype="<f4")
        bad = ~np.isfinite(x)
        if bad.any():
            i = int(np.argmax(bad))
            raise ProtocolError(
                ErrorCode.BAD_AUDIO,
                f"audio sample {i} of the message is {float(x[i])!r}; samples must be finite",
            )
    return len(data) // width


def _load_any(data: bytes | bytearray | memoryview | str) -> Any:
    if isinstance(data, str):
        return _json_loads(data)
    try:
        # Size is bounded by the transport (websockets max_size) before we get here.
        return msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many types for garbage; all mean "malformed"
        raise ProtocolError(
            ErrorCode.MALFORMED, f"not valid msgpack ({type(exc).__name__})"
        ) from None


def decode_server(data: bytes | bytearray | memoryview | str) -> ServerMessage:
    """One server WebSocket message (JSON text or msgpack binary) → a message.

    Used by clients and by the golden-example tests. Raises :class:`ProtocolError`.
    """
    return server_message_from_dict(_load_any(data))


def server_message_from_dict(obj: Any) -> ServerMessage:
    """A decoded JSON / msgpack object → a server message, validated."""
    if not isinstance(obj, dict):
        raise ProtocolError(ErrorCode.MALFORMED, f"message must be an object, got {echo(obj)}")
    t = obj.get("type")
    w = str(t)
    if t == "mouth":
        return _mouth_from(obj, _get(obj, "session", "str", what=w), w)
    if t == "mouths":
        session = _get(obj, "session", "str", what=w)
        frames = _get(obj, "frames", "list", what=w)
        if not frames:
            raise ProtocolError(ErrorCode.MALFORMED, "mouths message with no frames")
        for f in frames:
            if not isinstance(f, dict):
                raise ProtocolError(ErrorCode.MALFORMED, f"mouths frame={echo(f)} not an object")
        return Mouths(session, tuple(_mouth_from(f, session, "mouths frame") for f in frames))
    if t == "started":
        v = _get(obj, "v", "int", what=w)
        if v not in SUPPORTED_VERSIONS:
            raise ProtocolError(
                ErrorCode.UNSUPPORTED_VERSION, f"v={echo(v)} not in {SUPPORTED_VERSIONS}"
            )
        la = _get(obj, "lookahead_ms", "num?", None, what=w)
        return Started(
            session=_get(obj, "session", "str", what=w),
            latency_ms=_opt_float(_get(obj, "latency_ms", "num?", what=w)),
            latency_samples=_get(obj, "latency_samples", "int?", what=w),
            sample_rate=_get(obj, "sample_rate", "int", what=w),
            encoding=_get(obj, "encoding", "str", what=w),
            fps=_get(obj, "fps", "int", what=w),
            lookahead_ms=None if la is None else float(la),
            gender=_get(obj, "gender", "str", what=w),
            filter=_get(obj, "filter", "str", what=w),
            outputs=tuple(_get(obj, "outputs", "strs", what=w)),
            format=_get(obj, "format", "str", what=w),
            room=_get(obj, "room", "str?", None, what=w),
            tuning=_tuning_echo(obj["tuning"]) if "tuning" in obj else None,
            worker=_get(obj, "worker", "int?", None, what=w),
            mouths=_get(obj, "mouths", "bool", False, what=w),
            v=v,
        )
    if t == "dropped":
        return Dropped(_get(obj, "count", "int", what=w), _get(obj, "total", "int", what=w))
    if t == "ended":
        return Ended(
            session=_get(obj, "session", "str", what=w),
            frames=_get(obj, "frames", "int", what=w),
            samples=_get(obj, "samples", "int", what=w),
            reason=_get(obj, "reason", "str", EndReason.END.value, what=w),
        )
    if t == "error":
        code = _get(obj, "code", "str", what=w)
        try:
            ec = ErrorCode(code)
        except ValueError:
            raise ProtocolError(ErrorCode.MALFORMED, f"error code={echo(code)} unknown") from None
        return Error(ec, _get(obj, "message", "str", what=w))
    if t == "subscribed":
        return Subscribed(
            room=_get(obj, "room", "str", what=w),
            format=_get(obj, "format", "str", what=w),
            worker=_get(obj, "worker", "int?", None, what=w),
            v=_get(obj, "v", "int", PROTOCOL_VERSION, what=w),
        )
    raise ProtocolError(ErrorCode.UNKNOWN_TYPE, f"type={echo(t)} is not a server message")


def _mouth_from(obj: Mapping[str, Any], session: str, what: str) -> Mouth:
    """One frame object (a ``mouth`` message, or an element of ``mouths.frames``)."""
    # Unknown fields are ignored: servers may add fields within a version.
    fields = {k: v for k, v in obj.items() if k in OUTPUTS}
    if "key" in fields:
        _get(fields, "key", "int", what=what)
    if "lip_height" in fields:
        _get(fields, "lip_height", "num", what=what)
    return Mouth(
        session=session,
        frame=_get(obj, "frame", "int", what=what),
        sample=_get(obj, "sample", "int", what=what),
        time=float(_get(obj, "time", "num", what=what)),
        fields=fields,
    )


def _tuning_echo(obj: object) -> dict[str, TuningValue]:
    """``started.tuning``: an object of scalars. Names are not checked against
    :data:`TUNING_FIELDS`: a newer server may have settings this client does not know."""
    if not isinstance(obj, dict) or not all(_scalar(v) for v in obj.values()):
        raise ProtocolError(
            ErrorCode.MALFORMED, f"started tuning={echo(obj)} must be an object of scalars"
        )
    return dict(obj)


def _opt_float(v: float | None) -> float | None:
    return None if v is None else float(v)


# --- the publisher state machine --------------------------------------------------------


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

    def analysis_key(self) -> tuple[int, int, float, int]: ...

    def features_in(self, features: FrameFeatures) -> list[Frame]: ...


@dataclass(frozen=True, slots=True)
class Staged:
    """An audio message framed and waiting for its analysis: ``windows`` ``(m, win + 1)``
    are to go through ``formants.analyse`` with the plan ``key`` (rate, win, cut-off,
    order), alone or stacked with other sessions' windows of the same key."""

    key: tuple[int, int, float, int]
    windows: npt.NDArray[np.float64]


SessionFactory: TypeAlias = Callable[[Start], SessionLike]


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


def effective_tuning(params: Params) -> dict[str, TuningValue]:
    """Every :data:`TUNING_FIELDS` value of ``params``, as echoed in ``started``."""
    out: dict[str, TuningValue] = {k: getattr(params, k) for k in TUNING_FIELDS}
    return out


class State(enum.Enum):
    AWAIT_START = "await_start"  #: connected; only ``start`` is allowed
    STREAMING = "streaming"  #: audio and ``end`` allowed
    ENDED = "ended"  #: ``ended`` sent; the connection closes normally
    FAILED = "failed"  #: ``error`` sent; sticky


class PublishProtocol:
    """One publisher connection: client messages in, server messages out.

    Args:
        session_id: id the server chose for this session (echoed in every message).
        limits: per-connection bounds.
        room: room the publisher streams into, if any (echoed in ``started``).
        worker: index of the server process (echoed in ``started``), if known.
        session_factory: builds the engine session from a validated ``start``.

    After each :meth:`receive` the caller sends the returned messages in order; if the
    state is then ENDED or FAILED it closes with ``close_code(last message)``.
    """

    def __init__(
        self,
        session_id: str,
        limits: Limits = Limits(),
        *,
        room: str | None = None,
        worker: int | None = None,
        session_factory: SessionFactory = default_session_factory,
    ) -> None:
        self.session_id = session_id
        self.limits = limits
        self.room = room
        self.worker = worker
        self._factory = session_factory
        self._state = State.AWAIT_START
        self._session: SessionLike | None = None
        #: the same session, if it can take part in a batched analysis (see stage())
        self._batchable: BatchableSession | None = None
        self.start: Start | None = None
        #: samples accepted so far (the stream's sample clock)
        self.samples = 0
        #: frames emitted so far
        self.frames = 0
        self._max_samples = 0

    @property
    def state(self) -> State:
        return self._state

    def _transition(self, new: State) -> None:
        allowed = {
            State.AWAIT_START: (State.STREAMING, State.FAILED, State.ENDED),
            State.STREAMING: (State.ENDED, State.FAILED),
            State.ENDED: (),
            State.FAILED: (),
        }[self._state]
        if new not in allowed:
            raise InvalidState(f"transition {self._state.name} -> {new.name} not allowed")
        self._state = new

    def receive(self, data: bytes | bytearray | memoryview | str) -> list[ServerMessage]:
        """Feed one WebSocket message; returns the messages to send, in order."""
        if self._state in (State.ENDED, State.FAILED):
            raise InvalidState(f"receive() in state {self._state.name}")
        try:
            msg = decode_client(data, self.limits)
            return self._handle(msg)
        except ProtocolError as exc:
            return [self.fail(exc.code, exc.message)]

    def fail(self, code: ErrorCode, message: str) -> Error:
        """Enter FAILED (sticky) and return the error message to send before closing."""
        if self._state is not State.FAILED:
            self._transition(State.FAILED)
        return Error(code, message)

    def finish(self, reason: EndReason = EndReason.END) -> list[ServerMessage]:
        """End of input (``end``, shutdown, or the client hung up): flush the last frames.

        In AWAIT_START there is nothing to flush and nothing is returned.
        """
        if self._state is State.AWAIT_START:
            self._transition(State.ENDED)
            return []
        if self._state is not State.STREAMING:
            raise InvalidState(f"finish() in state {self._state.name}")
        assert self._session is not None and self.start is not None
        out = self._out(self._session.flush())
        self._transition(State.ENDED)
        out.append(Ended(self.session_id, self.frames, self.samples, reason.value))
        return out

    # -- internals

    def _out(self, frames: Sequence[Frame]) -> list[ServerMessage]:
        """The messages carrying ``frames``: one ``mouth`` each, or one ``mouths``."""
        assert self.start is not None
        sid, outputs = self.session_id, self.start.outputs
        self.frames += len(frames)
        mouths = [Mouth.from_frame(sid, f, outputs) for f in frames]
        if not self.start.mouths:
            return list(mouths)
        return [Mouths(sid, tuple(mouths))] if mouths else []

    def _handle(self, msg: ClientMessage) -> list[ServerMessage]:
        if isinstance(msg, Start):
            if self._state is not State.AWAIT_START:
                raise ProtocolError(ErrorCode.BAD_STATE, "start sent twice")
            try:
                session = self._factory(msg)
            except InvalidInput as exc:
                raise ProtocolError(ErrorCode.BAD_SETTINGS, str(exc)) from None
            self._session = session
            if isinstance(session, BatchableSession):  # checked once: it reads properties
                self._batchable = session
            self.start = msg
            self._max_samples = math.floor(self.limits.max_session_s * msg.sample_rate)
            self._transition(State.STREAMING)
            return [
                Started(
                    session=self.session_id,
                    latency_ms=_opt_float(session.latency_ms),
                    latency_samples=session.latency_samples,
                    sample_rate=msg.sample_rate,
                    encoding=msg.encoding,
                    fps=msg.fps,
                    lookahead_ms=msg.lookahead_ms,
                    gender=msg.gender,
                    filter=msg.filter,
                    outputs=msg.outputs,
                    format=msg.format,
                    room=self.room,
                    tuning=effective_tuning(session.params),
                    worker=self.worker,
                    mouths=msg.mouths,
                )
            ]
        if isinstance(msg, End):
            if self._state is not State.STREAMING:
                raise ProtocolError(ErrorCode.BAD_STATE, "end before start")
            return self.finish(EndReason.END)
        n = self._check_audio(msg)
        if n == 0:
            return []
        assert self._session is not None
        try:
            frames = self._session.push(msg.data)
        except InvalidInput as exc:
            raise ProtocolError(ErrorCode.BAD_AUDIO, str(exc)) from None
        self.samples += n
        return self._out(frames)

    def _check_audio(self, msg: Audio) -> int:
        """Samples in an audio message allowed now; raises ProtocolError otherwise."""
        if self._state is not State.STREAMING:
            raise ProtocolError(ErrorCode.BAD_STATE, "audio before start")
        assert self._session is not None and self.start is not None
        n = check_audio(msg.data, self.start.encoding)
        if self.samples + n > self._max_samples:
            raise ProtocolError(
                ErrorCode.SESSION_TOO_LONG,
                f"session over max_session_s={self.limits.max_session_s} of audio",
            )
        return n

    # -- the batched path: receive() in two halves around a shared analysis step

    def stage(self, data: bytes | bytearray | memoryview | str) -> list[ServerMessage] | Staged:
        """Like :meth:`receive`, but an audio message for a batching session stops after
        framing: the caller analyses :attr:`Staged.windows` (with other sessions', by
        :attr:`Staged.key`: ``lipstream.core.batch.analyse_many``) and passes the
        features to :meth:`complete`, before feeding this protocol anything else.

        Everything else (control messages, errors, sessions that cannot batch) is
        handled whole and its messages returned, as by :meth:`receive`.
        """
        if self._state in (State.ENDED, State.FAILED):
            raise InvalidState(f"stage() in state {self._state.name}")
        session = self._batchable
        if session is None:
            return self.receive(data)
        try:
            msg = decode_client(data, self.limits)
            if not isinstance(msg, Audio):
                return self._handle(msg)
            n = self._check_audio(msg)
            if n == 0:
                return []
            try:
                windows = session.frame_audio(msg.data)
            except InvalidInput as exc:
                raise ProtocolError(ErrorCode.BAD_AUDIO, str(exc)) from None
        except ProtocolError as exc:
            return [self.fail(exc.code, exc.message)]
        self.samples += n
        return Staged(session.analysis_key(), windows)

    def complete(self, staged: Staged, features: FrameFeatures) -> list[ServerMessage]:
        """The messages of an audio message that :meth:`stage` framed, given its features."""
        session = self._batchable
        assert session is not None and self._state is State.STREAMING
        return self._out(session.features_in(features))
