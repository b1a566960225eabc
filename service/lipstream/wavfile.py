"""Reading WAV files (path or bytes) into mono float samples.

Uses :mod:`scipy.io.wavfile`, which handles PCM 8/16/24/32-bit and float WAVs.
Stereo (or more channels) is downmixed by averaging.  Anything that is not a
readable WAV raises :class:`InvalidInput` with one line saying why.
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np
import numpy.typing as npt
from scipy.io import wavfile

from lipstream.core.errors import InvalidInput
from lipstream.core.params import ALLOWED_RATES


def read_wav(src: str | Path | bytes) -> tuple[npt.NDArray[np.float64], int]:
    """(samples in [-1, 1] as float64, sample_rate).  Validates the rate."""
    name = "request body" if isinstance(src, bytes) else str(src)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", wavfile.WavFileWarning)
            rate, data = wavfile.read(io.BytesIO(src) if isinstance(src, bytes) else src)
    except FileNotFoundError:
        raise InvalidInput(f"{name}: no such file") from None
    except (ValueError, EOFError, OSError) as exc:
        raise InvalidInput(f"{name}: not a readable WAV file ({exc})") from None
    if rate not in ALLOWED_RATES:
        raise InvalidInput(f"{name}: sample_rate={rate} not in {ALLOWED_RATES}")
    x = _to_float(data, name)
    if x.ndim == 2:
        x = x.mean(axis=1)
    if x.size and not np.all(np.isfinite(x)):
        raise InvalidInput(f"{name}: contains non-finite samples")
    return x, int(rate)


def _to_float(data: npt.NDArray[np.generic], name: str) -> npt.NDArray[np.float64]:
    if data.dtype == np.int16:
        return data.astype(np.float64) / 32768.0
    if data.dtype == np.int32:
        return data.astype(np.float64) / 2147483648.0
    if data.dtype == np.uint8:
        return (data.astype(np.float64) - 128.0) / 128.0
    if data.dtype.kind == "f":
        return data.astype(np.float64)
    raise InvalidInput(f"{name}: unsupported WAV sample type {data.dtype}")
