"""Reading WAV files (a path, bytes, or a stream of blocks) into mono float samples.

:class:`WavReader` is an incremental, sans-I/O RIFF/WAVE reader: feed it the file in
blocks of any size (``push``), get back the mono samples each block completed, and call
``finish`` at the end. It holds at most one partial chunk header and one partial sample
frame, so reading a file of any length needs memory for one block only (the server's
``POST /v1/analyze`` and ``lipstream analyze`` both stream through it).

Supported: PCM 8/16/24/32-bit and IEEE float 32/64-bit, plain or
``WAVE_FORMAT_EXTENSIBLE``, any number of channels (downmixed by averaging). The
scaling is scipy's: int16 / 2**15, 24- and 32-bit as left-justified int32 / 2**31,
uint8 (x − 128) / 128, floats unchanged.

A WAV written to a pipe cannot go back to fill in its sizes, so its writer puts a
placeholder in the data chunk's size: 0xFFFFFFFF, or 0x7FFFF000 (espeak-ng ``--stdout``,
sox). Either means "until the end": the audio is read to the end of the file, however
much it holds (:attr:`WavReader.until_end` says so), and a file that holds less than
the placeholder is not an error.

Anything else (not RIFF/WAVE, a header with 0 channels, 0 bits or a block size that
does not match, an oversized ``fmt`` chunk, a data chunk cut short, non-finite floats)
raises :class:`BadAudio` with one line naming the values. No text of any other
library's exceptions reaches the message.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt

from lipstream.core.errors import InvalidInput
from lipstream.core.params import ALLOWED_RATES

FloatArray = npt.NDArray[np.float64]

#: Largest ``fmt `` chunk accepted (the extensible header is 40 bytes; 0xFFFFFFF0 is a lie).
MAX_FMT_BYTES: Final = 1024
#: More channels than this is not a recording a mouth can follow.
MAX_CHANNELS: Final = 64
#: Rates outside this range are refused whatever the caller does with them.
MIN_RATE: Final = 1000
MAX_RATE: Final = 384_000
#: A data chunk size that writers of unbounded streams use for "until the end".
UNKNOWN_SIZE: Final = 0xFFFFFFFF
#: Data chunk sizes that mean "until the end" (the audio is read to the end of the file):
#: 0xFFFFFFFF, and 0x7FFFF000 (2 GiB − 4 KiB, the largest size that stays clear of
#: signed 32-bit overflow in the RIFF size; espeak-ng and sox write it to pipes).
UNTIL_END_SIZES: Final = frozenset({UNKNOWN_SIZE, 0x7FFFF000})
#: Block size for reading files from disk.
FILE_BLOCK: Final = 1 << 18

_PCM: Final = 1
_FLOAT: Final = 3
_EXTENSIBLE: Final = 0xFFFE
_SUPPORTED_BITS: Final = {_PCM: (8, 16, 24, 32), _FLOAT: (32, 64)}


class BadAudio(InvalidInput):
    """The audio is not a WAV file lipstream can read; the message says why, with values."""


@dataclass(frozen=True, slots=True)
class WavFormat:
    """What the ``fmt `` chunk says."""

    tag: int  #: 1 PCM, 3 IEEE float (an extensible header's sub-format)
    channels: int
    sample_rate: int
    bits: int
    block_align: int  #: bytes per sample frame (all channels)

    @property
    def bytes_per_second(self) -> int:
        return self.sample_rate * self.block_align

    def describe(self) -> str:
        kind = "float" if self.tag == _FLOAT else "PCM"
        return f"{self.sample_rate} Hz, {self.channels} channel(s), {self.bits}-bit {kind}"


def _parse_fmt(body: bytes, name: str) -> WavFormat:
    if len(body) < 16:
        raise BadAudio(f"{name}: fmt chunk of {len(body)} bytes is too short (need 16)")
    tag, channels, rate, _, block_align, bits = struct.unpack_from("<HHIIHH", body)
    if tag == _EXTENSIBLE:
        if len(body) < 40:
            raise BadAudio(
                f"{name}: extensible fmt chunk of {len(body)} bytes is too short (need 40)"
            )
        tag = struct.unpack_from("<H", body, 24)[0]  # the sub-format GUID's first field
    if tag not in _SUPPORTED_BITS:
        raise BadAudio(f"{name}: WAV format tag {tag} is not PCM (1) or IEEE float (3)")
    if not 1 <= channels <= MAX_CHANNELS:
        raise BadAudio(
            f"{name}: channels={channels} in the WAV header must be in 1..{MAX_CHANNELS}"
        )
    if bits not in _SUPPORTED_BITS[tag]:
        kind = "PCM" if tag == _PCM else "float"
        raise BadAudio(
            f"{name}: bits_per_sample={bits} in the WAV header; {kind} needs one of "
            f"{_SUPPORTED_BITS[tag]}"
        )
    if block_align != channels * (bits // 8):
        raise BadAudio(
            f"{name}: block_align={block_align} in the WAV header does not match "
            f"channels={channels} × {bits // 8} bytes"
        )
    if not MIN_RATE <= rate <= MAX_RATE:
        raise BadAudio(
            f"{name}: sample_rate={rate} in the WAV header must be in {MIN_RATE}..{MAX_RATE}"
        )
    return WavFormat(tag, channels, rate, bits, block_align)


def _decode(raw: bytes, fmt: WavFormat, name: str) -> FloatArray:
    """Whole sample frames → mono float64 (scipy's scaling, then the channel mean)."""
    if fmt.tag == _FLOAT:
        x = np.frombuffer(raw, dtype="<f4" if fmt.bits == 32 else "<f8").astype(np.float64)
        if x.size and not np.all(np.isfinite(x)):
            raise BadAudio(f"{name}: contains non-finite samples")
    elif fmt.bits == 8:
        x = (np.frombuffer(raw, dtype=np.uint8).astype(np.float64) - 128.0) / 128.0
    elif fmt.bits == 16:
        x = np.frombuffer(raw, dtype="<i2").astype(np.float64) / 32768.0
    elif fmt.bits == 32:
        x = np.frombuffer(raw, dtype="<i4").astype(np.float64) / 2147483648.0
    else:  # 24-bit: left-justify into int32, as scipy does
        b = np.frombuffer(raw, dtype=np.uint8).reshape(-1, 3).astype(np.int32)
        v = (b[:, 0] << 8) | (b[:, 1] << 16) | (b[:, 2] << 24)
        x = v.astype(np.float64) / 2147483648.0
    if fmt.channels > 1:
        mono: FloatArray = x.reshape(-1, fmt.channels).mean(axis=1)
        return mono
    return x


class WavReader:
    """Incremental WAV reader: ``push(block) → samples``, then ``finish()``.

    Theory of operation: a small state machine over RIFF chunks. ``_need`` bytes are
    gathered into ``_buf`` for the fixed-size parts (the 12-byte RIFF header, 8-byte
    chunk headers, the ``fmt `` body); other chunks are skipped by counting; the data
    chunk is decoded as it streams, keeping back only a partial sample frame.
    """

    def __init__(self, name: str = "audio") -> None:
        self.name = name
        self.format: WavFormat | None = None
        #: the data chunk's declared size in bytes (None before it, or "until the end")
        self.data_declared: int | None = None
        self.data_seen = 0
        #: the data chunk's size is a placeholder (:data:`UNTIL_END_SIZES`): read to the end
        self.until_end = False
        self.samples_out = 0
        self._buf = bytearray()
        self._state = "riff"
        self._need = 12
        self._skip = 0
        self._data_left: int | None = None
        self._pending_fmt = 0
        self._bytes_in = 0

    @property
    def sample_rate(self) -> int | None:
        return None if self.format is None else self.format.sample_rate

    def push(self, block: bytes | bytearray | memoryview) -> FloatArray:
        """Mono samples completed by ``block`` (possibly none). Raises :class:`BadAudio`."""
        mv = memoryview(block).cast("B")
        self._bytes_in += len(mv)
        out: list[FloatArray] = []
        while len(mv):
            if self._state == "data":
                mv = self._data(mv, out)
            elif self._state == "skip":
                n = min(self._skip, len(mv))
                self._skip -= n
                mv = mv[n:]
                if self._skip == 0:
                    self._expect_chunk()
            elif self._state == "after":
                break  # chunks after the data chunk (LIST, ...) are ignored
            else:
                take = min(self._need - len(self._buf), len(mv))
                self._buf += mv[:take]
                mv = mv[take:]
                if len(self._buf) == self._need:
                    data = bytes(self._buf)
                    self._buf.clear()
                    self._header(data)
        if not out:
            return np.zeros(0)
        return out[0] if len(out) == 1 else np.concatenate(out)

    def finish(self) -> None:
        """End of the file: raises :class:`BadAudio` if it ended early or had no audio."""
        name = self.name
        if self._state == "riff":
            raise BadAudio(f"{name}: not a WAV file ({self._bytes_in} bytes, no RIFF header)")
        if self.format is None:
            raise BadAudio(f"{name}: no fmt chunk before the end of the file")
        if self._state not in ("data", "after"):
            raise BadAudio(f"{name}: no data chunk before the end of the file")
        fmt = self.format
        if self._data_left and not self.until_end:
            declared = self.data_declared or 0
            raise BadAudio(
                f"{name}: the WAV header declares {declared} bytes of audio "
                f"({declared / fmt.bytes_per_second:.3g} s at {fmt.describe()}) "
                f"but the file holds only {self.data_seen} "
                f"({self.data_seen / fmt.bytes_per_second:.3g} s)"
            )
        if len(self._buf):
            raise BadAudio(
                f"{name}: the data chunk ends in a partial sample frame "
                f"({len(self._buf)} of {fmt.block_align} bytes)"
            )

    # -- the state machine

    def _expect_chunk(self) -> None:
        self._state, self._need = "chunk", 8

    def _header(self, data: bytes) -> None:
        name = self.name
        if self._state == "riff":
            if data[:4] != b"RIFF" or data[8:12] != b"WAVE":
                raise BadAudio(
                    f"{name}: not a WAV file (starts with {data[:4]!r}…{data[8:12]!r}, "
                    "expected b'RIFF'…b'WAVE')"
                )
            self._expect_chunk()
        elif self._state == "chunk":
            cid, size = data[:4], struct.unpack_from("<I", data, 4)[0]
            if cid == b"fmt ":
                if not 16 <= size <= MAX_FMT_BYTES:
                    raise BadAudio(f"{name}: fmt chunk size {size} must be in 16..{MAX_FMT_BYTES}")
                self._state, self._need, self._pending_fmt = "fmt", size, size & 1
            elif cid == b"data":
                if self.format is None:
                    raise BadAudio(f"{name}: data chunk before the fmt chunk")
                self.data_declared = None if size == UNKNOWN_SIZE else size
                # 0x7FFFF000 still bounds the chunk (a file that holds more has other
                # chunks after it), but the file may end before it.
                self.until_end = size in UNTIL_END_SIZES
                self._data_left = self.data_declared
                self._state = "data"
            else:
                self._skip = size + (size & 1)  # chunks are padded to even sizes
                self._state = "skip"
                if self._skip == 0:
                    self._expect_chunk()
        elif self._state == "fmt":
            if self.format is not None:
                raise BadAudio(f"{name}: a second fmt chunk")
            self.format = _parse_fmt(data, name)
            self._skip = self._pending_fmt
            if self._skip:
                self._state = "skip"
            else:
                self._expect_chunk()

    def _data(self, mv: memoryview, out: list[FloatArray]) -> memoryview:
        fmt = self.format
        assert fmt is not None
        n = len(mv) if self._data_left is None else min(self._data_left, len(mv))
        chunk, rest = mv[:n], mv[n:]
        self.data_seen += n
        if self._data_left is not None:
            self._data_left -= n
        align = fmt.block_align
        if self._buf:  # complete the partial frame left by the last block
            take = min(align - len(self._buf), len(chunk))
            self._buf += chunk[:take]
            chunk = chunk[take:]
            if len(self._buf) == align:
                out.append(_decode(bytes(self._buf), fmt, self.name))
                self._buf.clear()
        whole = len(chunk) - len(chunk) % align
        if whole:
            out.append(_decode(bytes(chunk[:whole]), fmt, self.name))
        self._buf += chunk[whole:]
        self.samples_out += sum(x.size for x in out)
        if self._data_left == 0:
            self._state = "after"
        return rest


def read_wav(src: str | Path | bytes) -> tuple[FloatArray, int]:
    """(samples in [-1, 1] as float64, sample_rate) of a whole file; the rate must be one
    of the protocol's (live streams); :class:`BadAudio` or :class:`InvalidInput` if not."""
    name = "request body" if isinstance(src, bytes) else str(src)
    r = WavReader(name)
    parts: list[FloatArray] = []
    if isinstance(src, bytes):
        parts.append(r.push(src))
    else:
        for block in read_blocks(src):
            parts.append(r.push(block))
    r.finish()
    rate = r.sample_rate
    assert rate is not None
    if rate not in ALLOWED_RATES:
        raise InvalidInput(f"{name}: sample_rate={rate} not in {ALLOWED_RATES}")
    return (np.concatenate(parts) if parts else np.zeros(0)), rate


def read_blocks(path: str | Path, block: int = FILE_BLOCK) -> Iterator[bytes]:
    """The file's bytes in blocks of ``block``; InvalidInput (not OSError) if unreadable."""
    try:
        with open(path, "rb") as fh:
            while data := fh.read(block):
                yield data
    except FileNotFoundError:
        raise InvalidInput(f"{path}: no such file") from None
    except OSError as exc:
        raise InvalidInput(f"{path}: cannot read ({exc.strerror})") from None


# --- resampling, for file paths (live streams keep the protocol's rates) ----------------


def nearest_rate(rate: int) -> int:
    """The allowed rate nearest ``rate`` (the higher one on a tie)."""
    return min(ALLOWED_RATES, key=lambda r: (abs(r - rate), -r))


class Resampler:
    """``scipy.signal.resample_poly(x, up, down)`` of a stream, block by block.

    Output sample ``n`` is ``Σ_k x[k] · h[n·down − k·up + half]`` with resample_poly's own
    filter (``firwin`` with a Kaiser β = 5 window, ``half = 10 · max(up, down)``, gain
    ``up``); samples past the end are zeros and there are ``ceil(n_in · up / down)``
    outputs, as resample_poly gives. Outputs are computed in fixed blocks of
    :data:`BLOCK` numbered from the start, so the result does not depend on how the
    input is split (and matches resample_poly of the whole signal to rounding).
    Memory: the input a block needs (``half / up`` samples on each side) and one block.
    """

    BLOCK: Final = 4096

    def __init__(self, rate_in: int, rate_out: int) -> None:
        from math import gcd

        from scipy.signal import firwin

        g = gcd(rate_in, rate_out)
        self.up, self.down = rate_out // g, rate_in // g
        m = max(self.up, self.down)
        self.half = 10 * m
        self.h = firwin(2 * self.half + 1, 1.0 / m, window=("kaiser", 5.0)) * self.up
        self.taps = -(-(2 * self.half + 1) // self.up) + 1  # input samples per output
        self._x = np.zeros(0)  # input from sample index self._x0 on
        self._x0 = 0
        self.n_in = 0
        self.n_out = 0  # outputs produced so far

    def _kstart(self, n: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
        return -((self.half - n * self.down) // self.up)  # ceil((n·down − half) / up)

    def _block(self, n0: int, n1: int) -> FloatArray:
        n = np.arange(n0, n1, dtype=np.int64)
        k = self._kstart(n)[:, None] + np.arange(self.taps, dtype=np.int64)[None, :]
        t = n[:, None] * self.down - k * self.up + self.half
        ok = (t >= 0) & (t < self.h.size) & (k >= 0) & (k < self.n_in)
        idx = np.clip(k - self._x0, 0, max(self._x.size - 1, 0))
        xs = self._x[idx] if self._x.size else np.zeros(k.shape)
        y: FloatArray = np.where(ok, xs * self.h[np.clip(t, 0, self.h.size - 1)], 0.0).sum(axis=1)
        return y

    def _run(self, final: bool) -> FloatArray:
        total = -(-self.n_in * self.up // self.down) if final else None
        out: list[FloatArray] = []
        while True:
            n0 = self.n_out
            n1 = n0 + self.BLOCK
            if total is not None:
                n1 = min(n1, total)
                if n1 <= n0:
                    break
            else:  # a block is done once the last input it needs has arrived
                last_needed = int(self._kstart(np.array([n1 - 1]))[0]) + self.taps - 1
                if last_needed >= self.n_in:
                    break
            out.append(self._block(n0, n1))
            self.n_out = n1
            # Keep only the input later blocks can still need.
            keep_from = max(int(self._kstart(np.array([n1]))[0]), 0)
            if keep_from > self._x0:
                self._x = self._x[keep_from - self._x0 :]
                self._x0 = keep_from
        return np.concatenate(out) if out else np.zeros(0)

    def push(self, x: FloatArray) -> FloatArray:
        """Resampled output that ``x`` completed (possibly none)."""
        if x.size:
            self._x = np.concatenate([self._x, x]) if self._x.size else x.copy()
            self.n_in += x.size
        return self._run(final=False)

    def flush(self) -> FloatArray:
        """The rest of the output (the input ends here)."""
        return self._run(final=True)
