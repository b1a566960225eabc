"""Opus packets → PCM for the engine, through libopus (PyAV's ``libopus`` decoder).

The core protocol takes coded audio through an injected
:class:`~lipstream.core.protocol.AudioDecoder`; this is that decoder for
``"encoding": "opus"`` (PROTOCOL.md §Audio, Opus). One :class:`OpusDecoder` per stream:
Opus is stateful (its packets predict from the ones before), so the packets of a stream
go through one decoder in order.

FFmpeg's libopus wrapper always decodes at 48 kHz; a 16 kHz stream goes through
libswresample after it (``av.AudioResampler``), which delays the PCM by a few samples
and keeps them until the next packet: the sample clock counts what came out.

Packet loss: a WebSocket does not lose messages, and the framing has no sequence
number, so the decoder cannot see a gap. A packet the client never sent is simply
missing audio: the stream's sample clock (and every later frame's ``sample``) runs
that much behind the sender's. A publisher that drops packets should send the
decoder's concealment itself or use WebRTC (whose RTP sequence numbers do carry it).
"""

from __future__ import annotations

from typing import Final

import av
import av.error
import numpy as np

from lipstream.core.errors import InvalidInput
from lipstream.core.protocol import OPUS_RATES, Start

#: libopus decodes at this rate in FFmpeg's wrapper.
DECODE_RATE: Final = 48000
#: Longest Opus packet: 120 ms at 48 kHz (RFC 6716 §3.2.1), the most one packet yields.
MAX_PACKET_SAMPLES: Final = 5760


class OpusDecoder:
    """One stream's Opus packets → mono ``s16le`` bytes at ``sample_rate``.

    Args:
        sample_rate: 48000 or 16000 (:data:`~lipstream.core.protocol.OPUS_RATES`).
    """

    def __init__(self, sample_rate: int) -> None:
        if sample_rate not in OPUS_RATES:
            raise InvalidInput(
                f"sample_rate={sample_rate!r} with encoding 'opus' not in {OPUS_RATES}"
            )
        self.sample_rate = sample_rate
        ctx = av.CodecContext.create("libopus", "r")
        assert isinstance(ctx, av.AudioCodecContext)
        ctx.sample_rate = DECODE_RATE
        ctx.layout = "mono"  # libopus downmixes a stereo stream
        ctx.format = "s16"
        ctx.open()
        self._ctx = ctx
        self._resampler = (
            None
            if sample_rate == DECODE_RATE
            else av.AudioResampler(format="s16", layout="mono", rate=sample_rate)
        )

    def decode(self, packet: bytes) -> bytes:
        """One Opus packet (non-empty) → its samples; InvalidInput if it is not Opus."""
        try:
            frames = self._ctx.decode(av.Packet(packet))
        except av.error.FFmpegError:
            # FFmpeg's text names its own function, not the client's data: not sent.
            raise InvalidInput(
                f"audio message of {len(packet)} bytes is not an Opus packet "
                f"(first bytes {packet[:8].hex()})"
            ) from None
        if self._resampler is not None:
            frames = [o for f in frames for o in self._resampler.resample(f)]
        if not frames:
            return b""
        pcm = [np.ascontiguousarray(f.to_ndarray().reshape(-1), dtype="<i2") for f in frames]
        return b"".join(p.tobytes() for p in pcm)


def make_decoder(start: Start) -> OpusDecoder:
    """The :class:`~lipstream.core.protocol.DecoderFactory` for ``"opus"``."""
    return OpusDecoder(start.sample_rate)


#: What :class:`~lipstream.core.protocol.PublishProtocol` takes as ``decoders``.
DECODERS: Final = {"opus": make_decoder}
