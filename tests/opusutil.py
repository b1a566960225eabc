"""Opus for the tests: packets as an Opus library makes them, and the reference keys.

The reference is what the issue asks the paths to agree with: ``lipstream analyze`` of
the same audio passed through Opus at the same bitrate, and *the same* Opus: the PCM
decoded (libopus through PyAV, as server/opus.py and aiortc decode) from the very packets
the path carried, from the first one on (:func:`packet_frames`). Another encoding of the
same audio at the same bitrate is not the same signal to the engine: the keys of opusenc
at 24 and at 25 kbit/s differ on a sixth of the frames (bench/RESULTS.md, "Opus and the
keys"). :func:`reference_frames` is that other encoding (opusenc/opusdec), for a path
whose packets are not at hand. ``opusdec`` cuts the encoder's look-ahead (the Ogg
header's pre-skip, 312 samples at 48 kHz from libopus); a stream decoder (RTP, one
packet per message) keeps it, so that reference puts it back in front.
"""

from __future__ import annotations

import fractions
import json
import shutil
import subprocess
from pathlib import Path
from typing import Any

import av
import numpy as np
from scipy.io import wavfile
from scipy.signal import resample_poly

import harness
from lipstream.files import analyze_file

#: libopus's encoder look-ahead at 48 kHz (the pre-skip ``opusenc`` writes).
PRE_SKIP_48K = 312
#: Samples per 20 ms packet at 48 kHz.
PACKET_48K = 960


def to_48k(x: np.ndarray, sr: int) -> np.ndarray:
    """Float or int16 mono at ``sr`` → int16 at 48 kHz (scipy's polyphase filter)."""
    xf = x.astype(np.float64) / (32768.0 if x.dtype == np.int16 else 1.0)
    g = np.gcd(48000, sr)
    y = resample_poly(xf, 48000 // g, sr // g) if sr != 48000 else xf
    return (np.clip(y, -1.0, 1.0) * 32767).astype(np.int16)


def opus_packets(x48: np.ndarray, bitrate: int) -> list[bytes]:
    """int16 mono 48 kHz → 20 ms Opus packets (libopus through PyAV), as WebCodecs'
    ``AudioEncoder`` or any Opus library hands them out: one packet per frame, no container."""
    enc = av.CodecContext.create("libopus", "w")
    assert isinstance(enc, av.AudioCodecContext)
    enc.sample_rate = 48000
    enc.layout = "mono"
    enc.format = "s16"
    enc.bit_rate = bitrate
    enc.time_base = fractions.Fraction(1, 48000)
    enc.open()
    x = np.concatenate([x48, np.zeros((-len(x48)) % PACKET_48K, np.int16)])
    out: list[bytes] = []
    for i in range(0, len(x), PACKET_48K):
        f = av.AudioFrame.from_ndarray(x[None, i : i + PACKET_48K], format="s16", layout="mono")
        f.sample_rate = 48000
        f.pts = i
        out += [bytes(p) for p in enc.encode(f)]
    out += [bytes(p) for p in enc.encode(None)]
    return out


def decode_packets(packets: list[bytes], rate: int) -> np.ndarray:
    """Opus packets → int16 mono at ``rate``, as a stream decoder makes it: libopus
    through PyAV (one decoder, the packets in order, from the first: the encoder's
    look-ahead kept), then libswresample to ``rate`` (FFmpeg's libopus decodes at 48 kHz)."""
    dec = av.CodecContext.create("libopus", "r")
    assert isinstance(dec, av.AudioCodecContext)
    dec.sample_rate = 48000
    dec.layout = "mono"
    dec.format = "s16"
    dec.open()
    res = None if rate == 48000 else av.AudioResampler(format="s16", layout="mono", rate=rate)
    out: list[np.ndarray] = []
    for p in packets:
        frames = dec.decode(av.Packet(p))
        if res is not None:
            frames = [o for f in frames for o in res.resample(f)]
        out += [f.to_ndarray().reshape(-1).astype(np.int16) for f in frames]
    return np.concatenate(out) if out else np.zeros(0, np.int16)


def packet_keys(packets: list[bytes], rate: int, tmp: Path, fps: int = 24) -> np.ndarray:
    """The ``key`` of each frame of :func:`packet_frames`."""
    return np.array([f["key"] for f in packet_frames(packets, rate, tmp, fps)])


def packet_frames(
    packets: list[bytes], rate: int, tmp: Path, fps: int = 24
) -> list[dict[str, Any]]:
    """The reference of the issue, on the bitstream the path carried: every frame of
    ``lipstream analyze`` of the PCM decoded from ``packets`` (:func:`decode_packets`),
    sample 0 the first packet's."""
    dec = tmp / f"packets-{rate}.wav"
    wavfile.write(dec, rate, decode_packets(packets, rate))
    frames: list[dict[str, Any]] = json.loads(analyze_file(str(dec), fps=fps))["frames"]
    return frames


def reference_keys(
    x48: np.ndarray, bitrate: int, rate: int, tmp: Path, fps: int = 24
) -> np.ndarray:
    """The ``key`` of each frame of :func:`reference_frames`."""
    return np.array([f["key"] for f in reference_frames(x48, bitrate, rate, tmp, fps)])


def reference_frames(
    x48: np.ndarray, bitrate: int, rate: int, tmp: Path, fps: int = 24
) -> list[dict[str, Any]]:
    """Every frame of ``lipstream analyze`` on ``x48`` through opusenc/opusdec at
    ``bitrate`` bit/s, decoded at ``rate``, with the encoder's look-ahead kept in front:
    the same audio through *an* Opus encoding at the same bitrate, not the stream's own
    (for a path whose packets are not at hand: the browser's WHIP, whose encoder is
    Chromium's)."""
    for tool in ("opusenc", "opusdec"):
        assert shutil.which(tool), f"{tool} is required by the tests (apt-get install opus-tools)"
    src, coded, dec = tmp / "ref-in.wav", tmp / "ref.opus", tmp / "ref-out.wav"
    wavfile.write(src, 48000, x48)
    limit = harness.deadline(60)
    subprocess.run(
        ["opusenc", "--quiet", "--bitrate", f"{bitrate / 1000:g}", "--framesize", "20", src, coded],
        check=True,
        timeout=limit,
    )
    subprocess.run(
        ["opusdec", "--quiet", "--rate", str(rate), coded, dec], check=True, timeout=limit
    )
    sr, y = wavfile.read(dec)
    assert sr == rate, (sr, rate)
    y = np.concatenate([np.zeros(PRE_SKIP_48K * rate // 48000, np.int16), y])
    wavfile.write(dec, rate, y)
    frames: list[dict[str, Any]] = json.loads(analyze_file(str(dec), fps=fps))["frames"]
    return frames


def agreement(keys: list[int] | np.ndarray, ref: np.ndarray, max_lag: int = 0) -> tuple[float, int]:
    """Share of frames whose key equals the reference's, over their common length, at the
    best lag in ``-max_lag..max_lag`` frames (a browser's microphone starts mid-file);
    returns (share, lag)."""
    k = np.asarray(keys)
    best = (-1.0, 0)
    for lag in range(-max_lag, max_lag + 1):
        a, b = (k[lag:], ref) if lag >= 0 else (k, ref[-lag:])
        n = min(len(a), len(b))
        if n:
            best = max(best, (float(np.mean(a[:n] == b[:n])), lag))
    return best


#: Keys that must agree with ``lipstream analyze`` of the PCM decoded from the packets the
#: path carried (:func:`packet_keys`): the issue's 95 %. Measured 1.000 on every Python
#: path (tests/server/test_opus.py, test_whip.py, e2e/test_whip_cli.py).
KEY_AGREEMENT = 0.95
#: Keys that must agree with ``lipstream analyze`` of the same audio through *another*
#: Opus encoding at the same bitrate (opusenc/opusdec: :func:`reference_keys`): that the
#: packets carry the speech given, which a reference decoded from them cannot tell. The
#: bound these tests had before, below what they measure (bench/RESULTS.md, "Key agreement
#: per ingest path": the engine's keys move that much between encodings of the same speech).
OTHER_ENCODING_AGREEMENT = 0.90
