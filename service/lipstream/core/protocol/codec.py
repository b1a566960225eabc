"""Wire forms of protocol messages: JSON text and msgpack binary, both ways.

Decoding is total: :func:`decode_client` and :func:`decode_server` turn *any* bytes or
text into either a message or a :class:`~lipstream.core.protocol.errors.ProtocolError`
whose message names the bad value (repr cut to ``MAX_ECHO`` characters so that clients
cannot make us echo megabytes).
"""

from __future__ import annotations

import json
from typing import Any, TypeAlias

import msgpack

from lipstream.core.protocol.errors import ErrorCode, ProtocolError
from lipstream.core.protocol.limits import DEFAULT_LIMITS, Limits
from lipstream.core.protocol.messages import (
    Audio,
    ClientMessage,
    End,
    Mouth,
    Mouths,
    ServerMessage,
    Start,
    client_message_from_dict,
    server_message_from_dict,
)

#: One WebSocket message as the I/O layer has it: ``str`` for a text frame, bytes-like
#: for a binary one.
WebSocketData: TypeAlias = bytes | bytearray | memoryview | str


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


def decode_client(data: WebSocketData, limits: Limits = DEFAULT_LIMITS) -> ClientMessage:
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
        return client_message_from_dict(_json_loads(data))
    if len(data) > limits.max_audio_bytes:
        raise ProtocolError(
            ErrorCode.TOO_BIG,
            f"audio message of {len(data)} bytes over max_audio_bytes={limits.max_audio_bytes}",
        )
    return Audio(bytes(data))


def _load_any(data: WebSocketData) -> Any:
    if isinstance(data, str):
        return _json_loads(data)
    try:
        # Size is bounded by the transport (websockets max_size) before we get here.
        return msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many types for garbage; all mean "malformed"
        raise ProtocolError(
            ErrorCode.MALFORMED, f"not valid msgpack ({type(exc).__name__})"
        ) from None


def decode_server(data: WebSocketData) -> ServerMessage:
    """One server WebSocket message (JSON text or msgpack binary) → a message.

    Used by clients and by the golden-example tests. Raises :class:`ProtocolError`.
    """
    return server_message_from_dict(_load_any(data))
