"""PCM decoding and framing: any chunk size in, fixed analysis windows out.

Time is integer samples.  Analysis frame ``j`` is centred on sample
``c_j = (j * sample_rate) // 100`` (10 ms hop, exact for 22050 Hz too) and covers
``[c_j - win//2, c_j - win//2 + win)``; samples before 0 are zeros.  One extra sample
before the window is kept for the pre-emphasis filter.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Final

import numpy as np
import numpy.typing as npt

from lipstream.core.errors import InvalidInput
from lipstream.core.params import ANALYSIS_RATE_HZ, WINDOW_S

#: Bytes per sample of each PCM encoding (PROTOCOL.md §Audio); its keys are the encodings.
SAMPLE_WIDTH: Final[Mapping[str, int]] = {"s16le": 2, "f32le": 4}
ENCODINGS: Final[tuple[str, ...]] = tuple(SAMPLE_WIDTH)
FloatArray = npt.NDArray[np.float64]


def decode(
    data: bytes | bytearray | memoryview | npt.NDArray[np.generic], encoding: str
) -> FloatArray:
    """Little-endian PCM bytes (or a 1-D array) → float64 samples in [-1, 1].

    Raises InvalidInput for a byte count that is not a whole number of samples,
    for non-finite floats and for arrays that are not 1-D int16/float.
    """
    if isinstance(data, np.ndarray):
        if data.ndim != 1:
            raise InvalidInput(f"audio array must be 1-D (mono), got shape {data.shape}")
        if data.dtype == np.int16:
            return data.astype(np.float64) / 32768.0
        if data.dtype.kind == "f":
            x = data.astype(np.float64)
            _check_finite(x)
            return x
        raise InvalidInput(f"audio array dtype={data.dtype} must be int16 or float32/float64")
    if encoding not in ENCODINGS:
        raise InvalidInput(f"encoding={encoding!r} not in {ENCODINGS}")
    buf = bytes(data)
    width = SAMPLE_WIDTH[encoding]
    if len(buf) % width:
        raise InvalidInput(
            f"audio chunk of {len(buf)} bytes is not a whole number of {encoding} samples "
            f"({width} bytes each)"
        )
    if encoding == "s16le":
        return np.frombuffer(buf, dtype="<i2").astype(np.float64) / 32768.0
    x = np.frombuffer(buf, dtype="<f4").astype(np.float64)
    _check_finite(x)
    return x


def _check_finite(x: FloatArray) -> None:
    bad = ~np.isfinite(x)
    if bad.any():
        i = int(np.argmax(bad))
        raise InvalidInput(
            f"audio sample {i} of the chunk is {float(x[i])!r}; samples must be finite"
        )


def window_length(sample_rate: int) -> int:
    """Samples in the 32 ms analysis window (rounded)."""
    return round(WINDOW_S * sample_rate)


def frame_centre(j: int, sample_rate: int) -> int:
    """Sample on which analysis frame ``j`` is centred."""
    return (j * sample_rate) // ANALYSIS_RATE_HZ


#: Up to this many windows per push are copied as slices, more by one gather.
SLICE_ROWS = 16


class Framer:
    """Turns a stream of samples into analysis windows, whatever the chunk sizes.

    ``push(x)`` returns a ``(m, win + 1)`` array: the windows of every analysis
    frame that became complete, each with one sample of history in column 0 for
    the pre-emphasis.  ``flush()`` returns the windows of frames centred before the
    end of the stream, padded with zeros.  State: a buffer starting at absolute
    sample ``_start``; it never holds more than one window plus one chunk.
    """

    def __init__(self, sample_rate: int) -> None:
        self.sample_rate = sample_rate
        self.win = window_length(sample_rate)
        self.half = self.win // 2
        self.next_frame = 0  # index of the next analysis frame to cut
        self.total = 0  # samples received
        self._start = 0  # absolute index of _buf[0]
        self._buf: FloatArray = np.zeros(0)

    def _first_needed(self) -> int:
        return frame_centre(self.next_frame, self.sample_rate) - self.half - 1

    def push(self, x: FloatArray) -> FloatArray:
        self._buf = np.concatenate([self._buf, x]) if self._buf.size else x.copy()
        self.total += x.size
        return self._cut(self.total)

    def flush(self) -> FloatArray:
        """Windows for the remaining frames centred on samples < total (zero padded)."""
        last = self.frames_for(self.total)
        ends = [
            frame_centre(j, self.sample_rate) - self.half + self.win
            for j in range(self.next_frame, last)
        ]
        if not ends:
            return np.zeros((0, self.win + 1))
        pad = max(ends) - self.total
        if pad > 0:
            self._buf = np.concatenate([self._buf, np.zeros(pad)])
        return self._cut(self.total + max(pad, 0), limit=last)

    def frames_for(self, n_samples: int) -> int:
        """Number of analysis frames centred on samples ``< n_samples``."""
        return -(-n_samples * ANALYSIS_RATE_HZ // self.sample_rate)

    def _cut(self, available: int, limit: int | None = None) -> FloatArray:
        sr, half, win = self.sample_rate, self.half, self.win
        js = []
        j = self.next_frame
        while (limit is None or j < limit) and frame_centre(j, sr) - half + win <= available:
            js.append(j)
            j += 1
        if not js:
            return np.zeros((0, win + 1))
        # Start of each window in the buffer, with the history sample; increasing.
        rel = [frame_centre(k, sr) - half - 1 - self._start for k in js]
        # Left zero padding for frames reaching before sample 0.
        padl = max(0, -rel[0])
        buf = np.concatenate([np.zeros(padl), self._buf]) if padl else self._buf
        if len(rel) <= SLICE_ROWS:  # a few rows: slices, fewer numpy calls than a gather
            out = np.empty((len(rel), win + 1))
            for r, s in enumerate(rel):
                out[r] = buf[s + padl : s + padl + win + 1]
        else:
            out = buf[np.add.outer(np.array(rel) + padl, np.arange(win + 1))]
        self.next_frame = j
        keep_from = self._first_needed()
        drop = keep_from - self._start
        if drop > 0:
            self._buf = self._buf[drop:]
            self._start = keep_from
        return out
