"""The lipstream wire protocol, sans-I/O: messages, codecs, limits, and the publisher state machine.

``PROTOCOL.md`` at the repository root is the specification; this package is its code.
Section names in comments (``§Start``) refer to that file. Split the way h11 and
websockets split theirs, one concern a module:

- :mod:`~lipstream.core.protocol.errors`: error codes, close codes, :class:`ProtocolError`.
- :mod:`~lipstream.core.protocol.limits`: :class:`Limits`, the per-connection bounds.
- :mod:`~lipstream.core.protocol.messages`: the message dataclasses, the protocol's
  constants, and the validation of decoded objects into messages.
- :mod:`~lipstream.core.protocol.codec`: JSON and msgpack wire forms, both ways.
- :mod:`~lipstream.core.protocol.publisher`: :class:`PublishProtocol`, the publisher
  state machine (its docstring is the theory of operation).
- :mod:`~lipstream.core.protocol.session_factory`: what the protocol needs of a session,
  and the one door to the engine.

None of them imports the engine at import time, so a client that only decodes messages
never loads numba (``tests/core/test_protocol_split.py`` checks it). This module
re-exports every public name, so ``from lipstream.core.protocol import X`` is the API.
"""

from __future__ import annotations

# The PCM encodings are the engine's (lipstream.core.pcm, engine-free too).
from lipstream.core.pcm import ENCODINGS, SAMPLE_WIDTH
from lipstream.core.protocol.codec import (
    WebSocketData,
    decode_client,
    decode_server,
    encode,
    encode_json,
    encode_msgpack,
)
from lipstream.core.protocol.errors import (
    CLOSE_CODES,
    CLOSE_GOING_AWAY,
    CLOSE_NORMAL,
    MAX_ECHO,
    ErrorCode,
    InvalidState,
    ProtocolError,
    echo,
)
from lipstream.core.protocol.limits import (
    DEFAULT_LIMITS,
    Limits,
)
from lipstream.core.protocol.messages import (
    CODED_ENCODINGS,
    DEFAULT_OUTPUTS,
    FORMATS,
    MAX_TUNING_KEYS,
    MOUTH_FORMATS,
    OPUS_RATES,
    OUTPUTS,
    PROTOCOL_VERSION,
    START_FIELDS,
    SUPPORTED_VERSIONS,
    TUNING_FIELDS,
    WIRE_ENCODINGS,
    Audio,
    ClientMessage,
    Dropped,
    End,
    Ended,
    EndReason,
    Error,
    Mouth,
    Mouths,
    ServerMessage,
    Start,
    Started,
    StreamSettings,
    Subscribed,
    TuningValue,
    check_audio,
    check_tuning,
    client_message_from_dict,
    close_code,
    parse_tuning_value,
    server_message_from_dict,
    settings_fields,
    start_from_dict,
)
from lipstream.core.protocol.publisher import (
    AudioDecoder,
    DecoderFactory,
    PublishProtocol,
    Staged,
    State,
    effective_tuning,
)
from lipstream.core.protocol.session_factory import (
    BatchableSession,
    SessionFactory,
    SessionLike,
    default_session_factory,
)

__all__ = [
    "CLOSE_CODES",
    "CLOSE_GOING_AWAY",
    "CLOSE_NORMAL",
    "CODED_ENCODINGS",
    "DEFAULT_LIMITS",
    "DEFAULT_OUTPUTS",
    "ENCODINGS",
    "FORMATS",
    "MAX_ECHO",
    "MAX_TUNING_KEYS",
    "MOUTH_FORMATS",
    "OPUS_RATES",
    "OUTPUTS",
    "PROTOCOL_VERSION",
    "SAMPLE_WIDTH",
    "START_FIELDS",
    "SUPPORTED_VERSIONS",
    "TUNING_FIELDS",
    "WIRE_ENCODINGS",
    "Audio",
    "AudioDecoder",
    "BatchableSession",
    "ClientMessage",
    "DecoderFactory",
    "Dropped",
    "End",
    "EndReason",
    "Ended",
    "Error",
    "ErrorCode",
    "InvalidState",
    "Limits",
    "Mouth",
    "Mouths",
    "ProtocolError",
    "PublishProtocol",
    "ServerMessage",
    "SessionFactory",
    "SessionLike",
    "Staged",
    "Start",
    "Started",
    "State",
    "StreamSettings",
    "Subscribed",
    "TuningValue",
    "WebSocketData",
    "check_audio",
    "check_tuning",
    "client_message_from_dict",
    "close_code",
    "decode_client",
    "decode_server",
    "default_session_factory",
    "echo",
    "effective_tuning",
    "encode",
    "encode_json",
    "encode_msgpack",
    "parse_tuning_value",
    "server_message_from_dict",
    "settings_fields",
    "start_from_dict",
]
