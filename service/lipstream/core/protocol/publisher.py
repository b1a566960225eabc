"""The publisher state machine: one ``/v1/publish`` connection, sans-I/O.

Theory of operation
-------------------
A publisher connection is a :class:`PublishProtocol`. The I/O layer feeds it every
WebSocket message it receives (``receive(data)``, ``bytes`` for binary frames, ``str``
for text frames) and gets back a list of server messages to send, in order.
When the last message returned is an :class:`Error` or an :class:`Ended`, the I/O
layer sends it and closes the WebSocket with ``close_code(message)``. Nothing here
raises on bad client input: a client mistake becomes an :class:`Error` message and the
sticky ``FAILED`` state (h11's rule, websockets' ``fail()``); API misuse by the server
code (feeding a closed protocol) raises :class:`InvalidState`.

States (one place owns the transitions: :meth:`PublishProtocol._transition`)::

    AWAIT_START --start--> STREAMING --end / finish()--> ENDED
         |                     |
         +------ bad input ----+----> FAILED  (sticky)

Coded audio (``"encoding": "opus"``) is decoded by an :class:`AudioDecoder` that the
I/O layer passes in (``decoders``, by encoding name): this package imports no codec, and
the engine session only ever sees PCM (``s16le`` at the ``start``'s rate).

The engine session is built by a ``session_factory`` (by default
:func:`~lipstream.core.protocol.session_factory.default_session_factory`); this module
never imports the engine itself.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, TypeAlias

import numpy as np
import numpy.typing as npt

from lipstream.core.errors import InvalidInput
from lipstream.core.frames import Frame
from lipstream.core.params import Params
from lipstream.core.protocol.codec import WebSocketData, decode_client
from lipstream.core.protocol.errors import ErrorCode, InvalidState, ProtocolError
from lipstream.core.protocol.limits import DEFAULT_LIMITS, Limits
from lipstream.core.protocol.messages import (
    CODED_ENCODINGS,
    TUNING_FIELDS,
    Audio,
    ClientMessage,
    End,
    Ended,
    EndReason,
    Error,
    Mouth,
    Mouths,
    ServerMessage,
    Start,
    Started,
    TuningValue,
    check_audio,
)
from lipstream.core.protocol.session_factory import (
    BatchableSession,
    SessionFactory,
    SessionLike,
    default_session_factory,
)

if TYPE_CHECKING:
    # formants imports the kernels (numba): for annotations only.
    from lipstream.core.formants import AnalysisKey, FrameFeatures
    from lipstream.core.tracker import LipHeightTracker, TrackOut


@dataclass(frozen=True, slots=True)
class Staged:
    """An audio message framed and waiting for its analysis: ``windows`` ``(m, win + 1)``
    are to go through ``formants.analyse`` with the plan ``key`` (rate, win, cut-off,
    order), alone or stacked with other sessions' windows of the same key; then their
    features through the session's ``tracker`` with other sessions' in one table
    (``lipstream.core.batch.track_many``; None: the session tracks nothing)."""

    key: AnalysisKey
    windows: npt.NDArray[np.float64]
    tracker: LipHeightTracker | None = None


class AudioDecoder(Protocol):
    """One stream's decoder of coded audio messages (an Opus packet each) into PCM.

    ``decode(packet)`` returns the packet's samples as mono ``s16le`` bytes at the
    stream's ``sample_rate`` (possibly none yet, for a decoder with a delay); it raises
    :class:`~lipstream.core.errors.InvalidInput` naming the packet when it cannot be
    decoded. It keeps its state between packets (Opus does).
    """

    def decode(self, packet: bytes) -> bytes: ...


#: Builds the decoder of a validated ``start`` whose encoding is coded (``"opus"``).
DecoderFactory: TypeAlias = Callable[[Start], AudioDecoder]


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
        decoders: decoder factories by coded encoding (``{"opus": ...}``); a ``start``
            naming a coded encoding that is not here gets ``bad_settings``.

    After each :meth:`receive` the caller sends the returned messages in order; if the
    state is then ENDED or FAILED it closes with ``close_code(last message)``.
    """

    def __init__(
        self,
        session_id: str,
        limits: Limits = DEFAULT_LIMITS,
        *,
        room: str | None = None,
        worker: int | None = None,
        session_factory: SessionFactory = default_session_factory,
        decoders: Mapping[str, DecoderFactory] | None = None,
    ) -> None:
        self.session_id = session_id
        self.limits = limits
        self.room = room
        self.worker = worker
        self._factory = session_factory
        self._decoders: Mapping[str, DecoderFactory] = decoders or {}
        #: this stream's decoder, when its encoding is coded
        self._decoder: AudioDecoder | None = None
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

    def receive(self, data: WebSocketData) -> list[ServerMessage]:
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
            decoder: AudioDecoder | None = None
            make: DecoderFactory | None = None
            pcm_start = msg
            if msg.encoding in CODED_ENCODINGS:
                make = self._decoders.get(msg.encoding)
                if make is None:
                    raise ProtocolError(
                        ErrorCode.BAD_SETTINGS,
                        f"encoding={msg.encoding!r} is not available on this server",
                    )
                # The engine gets the decoder's PCM.
                pcm_start = dataclasses.replace(msg, encoding="s16le")
            try:
                session = self._factory(pcm_start)
                if make is not None:
                    decoder = make(msg)
            except InvalidInput as exc:
                raise ProtocolError(ErrorCode.BAD_SETTINGS, str(exc)) from None
            self._session = session
            self._decoder = decoder
            if isinstance(session, BatchableSession):  # checked once: it reads properties
                self._batchable = session
            self.start = msg
            self._max_samples = math.floor(self.limits.max_session_s * msg.sample_rate)
            self._transition(State.STREAMING)
            latency_ms = session.latency_ms
            return [
                Started(
                    session=self.session_id,
                    latency_ms=None if latency_ms is None else float(latency_ms),
                    latency_samples=session.latency_samples,
                    sample_rate=msg.sample_rate,
                    encoding=msg.encoding,
                    # as asked, but the tuning: the one in effect, every value
                    settings=dataclasses.replace(
                        msg.settings, tuning=effective_tuning(session.params)
                    ),
                    format=msg.format,
                    room=self.room,
                    worker=self.worker,
                    mouths=msg.mouths,
                    lookahead_frames=(
                        None if latency_ms is None else session.params.lookahead_frames
                    ),
                )
            ]
        if isinstance(msg, End):
            if self._state is not State.STREAMING:
                raise ProtocolError(ErrorCode.BAD_STATE, "end before start")
            return self.finish(EndReason.END)
        pcm = self._pcm(msg)
        n = self._check_audio(pcm)
        if n == 0:
            return []
        assert self._session is not None
        try:
            frames = self._session.push(pcm)
        except InvalidInput as exc:
            raise ProtocolError(ErrorCode.BAD_AUDIO, str(exc)) from None
        self.samples += n
        return self._out(frames)

    def _pcm(self, msg: Audio) -> bytes:
        """An audio message's PCM: its bytes, or its packet decoded (coded encodings).

        An empty message is no packet: it does nothing, and the decoder never sees it.
        """
        if self._state is not State.STREAMING:
            raise ProtocolError(ErrorCode.BAD_STATE, "audio before start")
        if self._decoder is None or not msg.data:
            return msg.data
        try:
            return self._decoder.decode(msg.data)
        except InvalidInput as exc:
            raise ProtocolError(ErrorCode.BAD_AUDIO, str(exc)) from None

    def _check_audio(self, pcm: bytes) -> int:
        """Samples of PCM allowed now; raises ProtocolError otherwise."""
        if self._state is not State.STREAMING:
            raise ProtocolError(ErrorCode.BAD_STATE, "audio before start")
        assert self._session is not None and self.start is not None
        encoding = "s16le" if self._decoder is not None else self.start.encoding
        n = check_audio(pcm, encoding)
        if self.samples + n > self._max_samples:
            raise ProtocolError(
                ErrorCode.SESSION_TOO_LONG,
                f"session over max_session_s={self.limits.max_session_s} of audio",
            )
        return n

    # -- the batched path: receive() in two halves around a shared analysis step

    def stage(self, data: WebSocketData) -> list[ServerMessage] | Staged:
        """Like :meth:`receive`, but an audio message for a batching session stops after
        framing: the caller analyses :attr:`Staged.windows` (with other sessions', by
        :attr:`Staged.key`: ``lipstream.core.batch.analyse_stacked``), may track the
        features with :attr:`Staged.tracker` (``batch.track_many``) and passes the
        features (and tracker outputs) to :meth:`complete`, before feeding this protocol
        anything else.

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
            pcm = self._pcm(msg)
            n = self._check_audio(pcm)
            if n == 0:
                return []
            try:
                windows = session.frame_audio(pcm)
            except InvalidInput as exc:
                raise ProtocolError(ErrorCode.BAD_AUDIO, str(exc)) from None
        except ProtocolError as exc:
            return [self.fail(exc.code, exc.message)]
        self.samples += n
        return Staged(session.analysis_key(), windows, session.batch_tracker())

    def complete(
        self, staged: Staged, features: FrameFeatures, tracked: TrackOut | None = None
    ) -> list[ServerMessage]:
        """The messages of an audio message that :meth:`stage` framed, given its features
        and, where the caller advanced :attr:`Staged.tracker` over them
        (``batch.track_many``), their tracker outputs (None: the session tracks them)."""
        session = self._batchable
        assert session is not None and self._state is State.STREAMING
        return self._out(session.features_in(features, tracked))
