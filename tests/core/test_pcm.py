"""PCM decoding errors, and framing that does not depend on chunk sizes."""

from __future__ import annotations

import numpy as np
import pytest

from lipstream.core.errors import InvalidInput
from lipstream.core.pcm import Framer, decode


def test_odd_bytes_refused() -> None:
    with pytest.raises(InvalidInput, match="3 bytes is not a whole number of s16le"):
        decode(b"\x00\x01\x02", "s16le")
    with pytest.raises(InvalidInput, match="6 bytes is not a whole number of f32le"):
        decode(b"\x00" * 6, "f32le")


def test_non_finite_refused() -> None:
    data = np.array([0.0, np.nan, 0.1], dtype="<f4").tobytes()
    with pytest.raises(InvalidInput, match="sample 1 of the chunk is nan"):
        decode(data, "f32le")
    with pytest.raises(InvalidInput, match="inf"):
        decode(np.array([np.inf], dtype=np.float32), "f32le")


def test_arrays() -> None:
    assert decode(np.array([16384], dtype=np.int16), "s16le")[0] == 0.5
    with pytest.raises(InvalidInput, match=r"shape \(2, 2\)"):
        decode(np.zeros((2, 2)), "f32le")
    with pytest.raises(InvalidInput, match="dtype=int64"):
        decode(np.zeros(3, dtype=np.int64), "s16le")


def test_s16le_scaling() -> None:
    x = decode(np.array([-32768, 0, 32767], dtype="<i2").tobytes(), "s16le")
    assert x[0] == -1.0 and x[1] == 0.0 and x[2] == pytest.approx(1.0, abs=1e-4)


@pytest.mark.parametrize("sr", [16000, 22050, 44100])
def test_framer_chunk_invariance(sr: int) -> None:
    x = np.random.default_rng(1).normal(size=sr // 2)
    whole = Framer(sr)
    ref = np.concatenate([whole.push(x), whole.flush()])
    rng = np.random.default_rng(2)
    f = Framer(sr)
    parts, i = [], 0
    while i < x.size:
        n = int(rng.integers(1, 900))
        parts.append(f.push(x[i : i + n]))
        i += n
    parts.append(f.flush())
    got = np.concatenate(parts)
    assert got.shape == ref.shape
    np.testing.assert_array_equal(got, ref)
    # frame j is centred on (j * sr) // 100: its centre sample is x[c]
    j = 7
    c = (j * sr) // 100
    assert got[j, 1 + f.half] == x[c]
