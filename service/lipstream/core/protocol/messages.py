"""Protocol messages (§Messages): frozen dataclasses, and their validation from decoded objects.

Like h11's events: each message is a value; :func:`client_message_from_dict` and
:func:`server_message_from_dict` build one from a decoded JSON / msgpack object or raise a
:class:`~lipstream.core.protocol.errors.ProtocolError` that names the bad value. The wire
forms (bytes and text) are :mod:`lipstream.core.protocol.codec`'s.

Time is integer samples: every :class:`Mouth` carries the sample position it describes
(``sample``, at the session's input rate) besides ``frame`` and ``time``.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, TypeAlias

import numpy as np

from lipstream.core.errors import InvalidInput
from lipstream.core.frames import Frame
from lipstream.core.params import DEFAULT_FPS, TOP_LEVEL_PARAMS
from lipstream.core.pcm import ENCODINGS, SAMPLE_WIDTH
from lipstream.core.protocol.errors import (
    CLOSE_CODES,
    CLOSE_NORMAL,
    ErrorCode,
    ProtocolError,
    echo,
)

# Re-exported: the settings' own names, spelt here as the protocol always has.
from lipstream.core.settings import DEFAULT_OUTPUTS as DEFAULT_OUTPUTS
from lipstream.core.settings import OUTPUTS as OUTPUTS
from lipstream.core.settings import TUNING_FIELDS as TUNING_FIELDS
from lipstream.core.settings import StreamSettings as StreamSettings
from lipstream.core.settings import TuningValue as TuningValue
from lipstream.core.settings import is_tuning_value as _scalar
from lipstream.core.settings import parse_tuning_value as parse_tuning_value

#: Protocol version spoken by this module (``v`` in ``start`` and ``started``).
PROTOCOL_VERSION: Final = 1
SUPPORTED_VERSIONS: Final[tuple[int, ...]] = (1,)
#: Wire encodings of mouth-state messages (§Formats): ``start.format``, ``?format=``.
#: Control messages are always JSON text. (Not the file formats of ``lipstream analyze``,
#: which are :data:`lipstream.core.export.FORMATS`.)
MOUTH_FORMATS: Final[tuple[str, ...]] = ("msgpack", "json")
#: The old name of :data:`MOUTH_FORMATS`, kept while ``server/app.py`` imports it.
FORMATS: Final = MOUTH_FORMATS
# OUTPUTS (per-frame outputs a client may ask for; ``frame``, ``sample``, ``time`` are
# always sent), DEFAULT_OUTPUTS (those of a ``start`` that names none, in wire order),
# TUNING_FIELDS, TuningValue and parse_tuning_value are the settings' own
# (:mod:`lipstream.core.settings`), imported above and exported by the package.
#: Fields of :class:`~lipstream.core.params.Params` that are top-level ``start`` fields,
#: hence not tuning (:data:`lipstream.core.params.TOP_LEVEL_PARAMS`).
_TOP_LEVEL_PARAMS: Final = TOP_LEVEL_PARAMS
#: Compressed encodings ``start.encoding`` may name besides the PCM ones (§Audio): one
#: packet per binary message, decoded by the I/O layer (the core stays free of codecs).
CODED_ENCODINGS: Final[tuple[str, ...]] = ("opus",)
#: Every ``start.encoding``: the engine's PCM encodings, then the coded ones.
WIRE_ENCODINGS: Final[tuple[str, ...]] = ENCODINGS + CODED_ENCODINGS
#: ``sample_rate`` values allowed with ``"encoding": "opus"``: libopus decodes at 48 kHz,
#: or at 16 kHz for the cheaper analysis (§Audio, Opus).
OPUS_RATES: Final[tuple[int, ...]] = (48000, 16000)
#: Most keys one ``tuning`` object may hold (there are fewer tunable fields than this).
MAX_TUNING_KEYS: Final = 32


def settings_fields(s: StreamSettings) -> dict[str, Any]:
    """The settings' fields of ``start`` and ``started`` but ``tuning`` (sent only when
    set), in wire order."""
    return {
        "fps": s.fps,
        "lookahead_ms": s.lookahead_ms,
        "gender": s.gender,
        "filter": s.filter,
        "outputs": list(s.outputs),
    }


class _SettingsFields:
    """The settings' fields read on the message itself (``start.fps`` is
    ``start.settings.fps``), as they are spelt on the wire."""

    __slots__ = ()
    settings: StreamSettings

    @property
    def fps(self) -> int:
        return self.settings.fps

    @property
    def lookahead_ms(self) -> float | None:
        return self.settings.lookahead_ms

    @property
    def gender(self) -> str:
        return self.settings.gender

    @property
    def filter(self) -> str:
        return self.settings.filter

    @property
    def outputs(self) -> tuple[str, ...]:
        return self.settings.outputs


# --- messages ------------------------------------------------------------------------
# Frozen dataclasses, validated on the way in by the decoders (h11 / wsproto events).


@dataclass(frozen=True, slots=True)
class Start(_SettingsFields):
    """Client → server, JSON: open a session (§Start): the transport (``sample_rate``,
    ``encoding``), the stream's :class:`~lipstream.core.settings.StreamSettings` (whose
    fields are ``start`` fields of their own on the wire, and readable here as
    ``start.fps`` ...), and how frames are sent (``format``, ``mouths``)."""

    sample_rate: int
    encoding: str = "s16le"
    #: fps, gender, filter, lookahead_ms, outputs and ``tuning`` (further engine
    #: settings, names from :data:`TUNING_FIELDS`), checked by the engine.
    settings: StreamSettings = field(default_factory=StreamSettings)
    format: str = "msgpack"
    #: Send the frames decided by one audio message as one ``mouths`` message (§Mouths).
    mouths: bool = False
    v: int = PROTOCOL_VERSION

    @property
    def tuning(self) -> Mapping[str, TuningValue]:
        return self.settings.tuning

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "type": "start",
            "v": self.v,
            "sample_rate": self.sample_rate,
            "encoding": self.encoding,
            **settings_fields(self.settings),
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
class Started(_SettingsFields):
    """Server → client, JSON: the session is open; its settings and latency (§Started)."""

    session: str
    #: Algorithmic latency: audio needed after a frame's instant before it is sent.
    #: ``None`` for the offline filters, which send every frame after ``end``.
    latency_ms: float | None
    latency_samples: int | None
    sample_rate: int
    encoding: str
    #: The settings of the ``start``, echoed (``lookahead_ms`` as asked: ``None`` for the
    #: default), but for ``tuning``: the engine settings in effect, every
    #: :data:`TUNING_FIELDS` value, defaults included (empty: not sent, as by servers
    #: before this field was added; :attr:`tuning` is then ``None``).
    settings: StreamSettings
    format: str
    room: str | None = None
    #: Index of the server process serving this connection (``None``: not sent).
    worker: int | None = None
    #: ``True`` when frames come as ``mouths`` messages (sent only then).
    mouths: bool = False
    #: The look-ahead in effect, in output frames (``None``: offline filters, or not sent):
    #: ``lookahead_ms`` rounded to whole frames, at least one when it is above 0.
    lookahead_frames: int | None = None
    v: int = PROTOCOL_VERSION

    @property
    def tuning(self) -> Mapping[str, TuningValue] | None:
        """The engine settings in effect (``None``: not sent)."""
        return self.settings.tuning or None

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "type": "started",
            "v": self.v,
            "session": self.session,
            "latency_ms": self.latency_ms,
            "latency_samples": self.latency_samples,
            "sample_rate": self.sample_rate,
            "encoding": self.encoding,
            **settings_fields(self.settings),
            "format": self.format,
            "room": self.room,
        }
        if self.tuning is not None:
            d["tuning"] = dict(self.tuning)
        if self.worker is not None:
            d["worker"] = self.worker
        if self.mouths:
            d["mouths"] = True
        if self.lookahead_frames is not None:
            d["lookahead_frames"] = self.lookahead_frames
        return d


@dataclass(frozen=True, slots=True)
class Mouth:
    """Server → client, msgpack or JSON: one frame of mouth state (§Mouth).

    ``fields`` holds the requested outputs (``key``, ``lip_height``, ``viseme``, ...).
    ``frame_dict()`` is exactly the frame object of ``lipstream analyze`` JSON.
    ``wire`` caches the encoded message by format (``codec.encode``): one frame is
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
    ERROR = "error"  #: the publisher failed (an error, its idle timeout); subscribers only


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


def close_code(message: ServerMessage) -> int:
    """WebSocket close code that follows ``message`` when it is the last one sent
    (:data:`CLOSE_NORMAL` after anything but an error; a server shutting down closes
    with :data:`CLOSE_GOING_AWAY` whatever it sent last)."""
    if isinstance(message, Error):
        return CLOSE_CODES[message.code]
    return CLOSE_NORMAL


# --- validation of decoded objects ------------------------------------------------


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


#: The fields a ``start`` message may have (§Start).
START_FIELDS: Final = (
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


def start_from_dict(d: Mapping[str, Any]) -> Start:
    _check_fields(d, START_FIELDS, "start")
    v = _get(d, "v", "int", what="start")
    if v not in SUPPORTED_VERSIONS:
        raise ProtocolError(
            ErrorCode.UNSUPPORTED_VERSION, f"v={echo(v)} not in {SUPPORTED_VERSIONS}"
        )
    outputs = tuple(_get(d, "outputs", "strs", list(DEFAULT_OUTPUTS), what="start"))
    for o in outputs:
        _choice(o, "outputs", OUTPUTS)
    la = _get(d, "lookahead_ms", "num?", None, what="start")
    sample_rate = _get(d, "sample_rate", "int", what="start")
    encoding = _choice(
        _get(d, "encoding", "str", "s16le", what="start"), "encoding", WIRE_ENCODINGS
    )
    if encoding == "opus" and sample_rate not in OPUS_RATES:
        raise ProtocolError(
            ErrorCode.BAD_SETTINGS,
            f"sample_rate={sample_rate!r} with encoding 'opus' not in {OPUS_RATES}",
        )
    settings = StreamSettings(
        fps=_get(d, "fps", "int", DEFAULT_FPS, what="start"),
        lookahead_ms=None if la is None else float(la),
        gender=_get(d, "gender", "str", "auto", what="start"),
        filter=_get(d, "filter", "str", "streaming", what="start"),
        outputs=outputs,
        tuning=check_tuning(d["tuning"]) if "tuning" in d else {},
    )
    return Start(
        sample_rate=sample_rate,
        encoding=encoding,
        settings=settings,
        format=_choice(_get(d, "format", "str", "msgpack", what="start"), "format", MOUTH_FORMATS),
        mouths=_get(d, "mouths", "bool", False, what="start"),
        v=v,
    )


_CLIENT_TYPES: Final = ("start", "end")


def client_message_from_dict(obj: Any) -> Start | End:
    """A decoded JSON object → a client control message, validated."""
    if not isinstance(obj, dict):
        raise ProtocolError(ErrorCode.MALFORMED, f"message must be a JSON object, got {echo(obj)}")
    t = obj.get("type")
    if not isinstance(t, str):
        raise ProtocolError(ErrorCode.MALFORMED, f"type={echo(t)} must be a string")
    if t == "start":
        return start_from_dict(obj)
    if t == "end":
        _check_fields(obj, ("type",), "end")
        return End()
    raise ProtocolError(ErrorCode.UNKNOWN_TYPE, f"type={echo(t)} not in {_CLIENT_TYPES}")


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
        try:
            settings = StreamSettings(
                fps=_get(obj, "fps", "int", what=w),
                lookahead_ms=None if la is None else float(la),
                gender=_get(obj, "gender", "str", what=w),
                filter=_get(obj, "filter", "str", what=w),
                outputs=tuple(_get(obj, "outputs", "strs", what=w)),
                tuning=_tuning_echo(obj["tuning"]) if "tuning" in obj else {},
            )
        except InvalidInput as exc:
            raise ProtocolError(ErrorCode.MALFORMED, f"started {exc}") from None
        return Started(
            session=_get(obj, "session", "str", what=w),
            latency_ms=_opt_float(_get(obj, "latency_ms", "num?", what=w)),
            latency_samples=_get(obj, "latency_samples", "int?", what=w),
            sample_rate=_get(obj, "sample_rate", "int", what=w),
            encoding=_get(obj, "encoding", "str", what=w),
            settings=settings,
            format=_get(obj, "format", "str", what=w),
            room=_get(obj, "room", "str?", None, what=w),
            worker=_get(obj, "worker", "int?", None, what=w),
            mouths=_get(obj, "mouths", "bool", False, what=w),
            lookahead_frames=_get(obj, "lookahead_frames", "int?", None, what=w),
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
