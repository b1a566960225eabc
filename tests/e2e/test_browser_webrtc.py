"""The demo page's WebRTC (WHIP) and Opus-over-WebSocket paths in real headless Chromium.

A real ``lipstream serve``; Debian's Chromium (Playwright, ``clients/js/node_modules``)
with a speech WAV as its fake microphone and ``--allow-loopback-in-peer-connection``
(the service's host candidates are on 127.0.0.1). ``clients/js/test/e2e/webrtc.mjs``
drives one path per browser: the page publishes, frames come back (on the WHIP data
channel, or the WebSocket) and reach a room subscriber in a second tab.

Frames against ``lipstream analyze`` of the same audio passed through Opus at the same
bitrate, and the same Opus: the page (``?packets=1``) keeps the packets it sent (Opus over
the WebSocket: what its WebCodecs ``AudioEncoder`` handed to the socket; WHIP: what
Chromium's encoder handed to RTP, copied by an ``RTCRtpScriptTransform`` on the sender
that passes them on unchanged), and the reference is ``lipstream analyze`` of the PCM
decoded from them (libopus through PyAV, as the server and aiortc decode:
tests/opusutil.py ``packet_frames``), from the first packet the server decoded
(``packet_reference``). Asserted: key agreement ≥ ``KEY_AGREEMENT`` (0.95, the issue's)
over every frame both have. Measured: 1.000 on both paths in every run (WHIP 13 runs,
Opus over the WebSocket 10), the lip heights identical on every frame, and the first
packet the server decoded the first the page kept (WebSocket: by construction; WHIP: in
every run, ``start_packet`` 0; the RTP timestamps one packet apart throughout, asserted).

Also measured, and asserted with the bounds they had before: the same frames against
another Opus encoding of the same audio, opusenc/opusdec at the page's 32 kbit/s
(``reference_frames``): of the PCM the page fed its encoder (Opus over the WebSocket,
aligned exactly) and of the file (WHIP, aligned by lip height: ``aligned_reference``):
lip-height correlation ≥ 0.95, key agreement ≥ 0.80. Measured in the same runs: key
agreement 0.887–0.957 (WebSocket) and 0.857–0.947 (WHIP), lip-height correlation
0.973–0.991. That is the engine's key images' sensitivity to the codec (opusenc at 31
instead of 32 kbit/s changes 13 % of the keys: bench/webrtc.py), not the path: on the
path's own bitstream no frame differs.

The capture → frame latency of each path (the page stamps each speech onset as its
worklet sees it, and the first open frame after a pause as it arrives) is written to
``artifacts/e2e/results/latency-*.json`` for bench/webrtc.py; no test asserts a timing.
"""

from __future__ import annotations

import base64
import json
import shutil
import socket
import subprocess
import sys
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.io import wavfile
from scipy.signal import resample_poly

import harness

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from opusutil import KEY_AGREEMENT, packet_frames, reference_frames, to_48k

ROOT = Path(__file__).resolve().parents[2]
JS = ROOT / "clients" / "js"
E2E = JS / "test" / "e2e"
ARTIFACTS = ROOT / "artifacts" / "e2e"
CHROMIUM = "/usr/bin/chromium"
SENTENCE = "Bob made a map of the bay. Please, pass me the paper plates."
RATE = 48000
#: Silence before, between and after the three repetitions of the sentence (s).
GAP_S = 1.5
REPEATS = 3
BITRATE = 32000
SCRIPT_TIMEOUT_S = 240
#: Bounds against another Opus encoding of the same audio (opusenc: module docstring).
MIN_LIP_CORR = 0.95
MIN_KEY_AGREEMENT = 0.80
#: WHIP: the first packet the server decoded is searched among the page's first this many
#: (measured: always its first).
MAX_START_PACKETS = 25


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def server() -> Iterator[str]:
    port = free_port()
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    log = (ARTIFACTS / "serve-webrtc.log").open("wb")
    proc = harness.spawn(
        [*harness.LIPSTREAM, "serve", "--host", "127.0.0.1", "--port", str(port)],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"

    def healthy() -> bool:
        assert proc.poll() is None, "lipstream serve exited; see artifacts/e2e/serve-webrtc.log"
        try:
            with urllib.request.urlopen(f"{base}/healthz", timeout=harness.WAIT) as r:
                return bool(r.status == 200)
        except OSError:
            return False

    try:
        harness.wait_until(healthy, "lipstream serve answering /healthz", harness.START)
        yield base
    finally:
        harness.stop(proc)
        log.close()


@pytest.fixture(scope="module")
def mic(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    """The sentence three times, 1.5 s of silence around each, int16 48 kHz."""
    tmp = tmp_path_factory.mktemp("rtcmic")
    espeak = shutil.which("espeak-ng")
    assert espeak, "espeak-ng is required by the browser tests (apt-get install espeak-ng)"
    subprocess.run(
        [espeak, "-v", "en-us", "-w", str(tmp / "s.wav"), SENTENCE],
        check=True,
        timeout=harness.deadline(60),
    )
    sr, x = wavfile.read(tmp / "s.wav")
    y = resample_poly(x.astype(np.float64), RATE // 150, sr // 150)
    y = np.clip(np.round(y), -32768, 32767).astype(np.int16)
    gap = np.zeros(int(GAP_S * RATE), np.int16)
    z = np.concatenate([gap, *[np.concatenate([y, gap]) for _ in range(REPEATS)]])
    path = tmp / "speech3-48k.wav"
    wavfile.write(path, RATE, z)
    return path, z


def run_path(server: str, wav: Path, duration: float, path: str) -> dict[str, Any]:
    assert Path(CHROMIUM).exists(), f"{CHROMIUM} missing: apt-get install -y chromium"
    assert (JS / "node_modules" / "playwright-core").is_dir(), "run: npm ci --prefix clients/js"
    node = shutil.which("node")
    assert node, "node is required by the browser tests (apt-get install nodejs)"
    out = ARTIFACTS / "results"
    (out / f"webrtc-{path}-packets.json").unlink(missing_ok=True)  # not an earlier run's
    cmd = [node, str(E2E / "webrtc.mjs"), "--out", str(out), "--artifacts", str(ARTIFACTS)]
    cmd += ["--base", server, "--wav", str(wav), "--duration", f"{duration:.2f}"]
    cmd += ["--path", path, "--bitrate", str(BITRATE), "--packets", "1"]
    proc = harness.run(
        cmd, cwd=JS, capture_output=True, text=True, timeout=harness.deadline(SCRIPT_TIMEOUT_S)
    )
    assert proc.returncode == 0, f"webrtc.mjs --path {path} failed:\n{proc.stdout}\n{proc.stderr}"
    result: dict[str, Any] = json.loads((out / f"webrtc-{path}.json").read_text())
    return result


def _at(a: np.ndarray, b: np.ndarray, lag: int) -> tuple[np.ndarray, np.ndarray]:
    a, b = (a[lag:], b) if lag >= 0 else (a, b[-lag:])
    n = min(len(a), len(b))
    return a[:n], b[:n]


def compare(frames: list[dict[str, Any]], ref: list[dict[str, Any]], lag: int) -> dict[str, float]:
    """Key agreement (all frames; speech frames) and lip-height correlation at ``lag``."""
    k, rk = _at(np.array([f["key"] for f in frames]), np.array([f["key"] for f in ref]), lag)
    lip, rl = _at(
        np.array([f["lip_height"] for f in frames]), np.array([f["lip_height"] for f in ref]), lag
    )
    speech = rk > 0
    return {
        "key_agreement": float(np.mean(k == rk)),
        "speech_agreement": float(np.mean(k[speech] == rk[speech])),
        "lip_corr": float(np.corrcoef(lip, rl)[0, 1]),
        "frames_compared": int(k.size),
    }


def aligned_reference(frames: list[dict[str, Any]], x48: np.ndarray, tmp: Path) -> dict[str, Any]:
    """The WebRTC path: where in the file the RTP stream began is not known to the page.
    Chrome captures in 10 ms blocks from the file's start (``%noloop``) and its first
    packet starts on one, so the stream starts 480·m samples in: every such start mod
    one frame (multiples of 80 samples) is tried, with whole-frame lags; the one whose
    lip heights correlate best is taken (chosen by lip height, not by the key agreement
    asserted)."""
    lips = np.array([f["lip_height"] for f in frames])
    best: dict[str, Any] = {"lip_corr": -2.0}
    for shift in range(0, 2000, 80):
        ref = reference_frames(x48[shift:], BITRATE, RATE, tmp)
        rl = np.array([f["lip_height"] for f in ref])
        for lag in range(-120, 121):
            a, b = _at(lips, rl, lag)
            c = float(np.corrcoef(a, b)[0, 1])
            if c > best["lip_corr"]:
                best = {"lip_corr": c, "shift": shift, "lag": lag, "ref": ref}
    ref = best.pop("ref")
    return {**best, **compare(frames, ref, best["lag"])}


def sent_packets(path: str) -> list[dict[str, Any]]:
    """The Opus packets the page sent on ``path``, in order (webrtc.mjs writes them): each
    its ``data`` (bytes) and its timestamp (``rtpTimestamp`` for WHIP, the encoder's
    ``timestamp`` in µs for the WebSocket)."""
    rows = json.loads((ARTIFACTS / "results" / f"webrtc-{path}-packets.json").read_text())
    return [{**r, "data": base64.b64decode(r["data"])} for r in rows]


def packet_reference(
    frames: list[dict[str, Any]], packets: list[bytes], tmp: Path, max_start: int
) -> dict[str, Any]:
    """The frames against ``lipstream analyze`` of the PCM decoded from ``packets[k:]``
    (a fresh decoder from packet k, as the server's starts at the first packet it gets),
    k in ``0..max_start``: the k whose lip heights are identical on most frames (stopping
    at the first identical on ≥ 99 %), chosen by lip height, not by the key agreement
    asserted."""
    lips = np.array([f["lip_height"] for f in frames])
    best: dict[str, Any] = {"lip_identical": -1.0}
    for k in range(max_start + 1):
        ref = packet_frames(packets[k:], RATE, tmp)
        a, b = _at(lips, np.array([f["lip_height"] for f in ref]), 0)
        same = float(np.mean(a == b))
        if same > best["lip_identical"]:
            best = {"lip_identical": same, "start_packet": k, "ref": ref}
        if same >= 0.99:
            break
    ref = best.pop("ref")
    return {**best, **compare(frames, ref, 0)}


def latency(res: dict[str, Any]) -> list[float]:
    """Capture → frame latency (ms) of each speech onset the page saw both ends of."""
    on, arr = res["onsets"], res["openArrivals"]
    out = []
    for t in on:
        after = [a for a in arr if a > t]
        if after:
            out.append(after[0] - t)
    return out


@pytest.mark.parametrize("path", ["webrtc", "opus", "pcm"])
def test_the_demo_publishes_over_each_path(
    server: str, mic: tuple[Path, np.ndarray], tmp_path: Path, path: str
) -> None:
    wav, x48 = mic
    duration = x48.size / RATE
    res = run_path(server, wav, duration, path)
    assert not [e for e in res["log"] if "pageerror" in e], res["log"]
    assert res["error"] is None, res["error"]
    assert res["path"] == path, res["pathText"]
    said = {"webrtc": "WebRTC (WHIP", "opus": "Opus over the WebSocket", "pcm": "PCM over"}[path]
    assert said in res["pathText"], res["pathText"]
    started, ended = res["started"], res["ended"]
    assert started["sample_rate"] == (16000 if path == "pcm" else 48000), started
    assert started["encoding"] == {"webrtc": "s16le", "opus": "opus", "pcm": "s16le"}[path]
    frames = res["frames"]
    assert [f["frame"] for f in frames] == list(range(len(frames)))
    assert ended["type"] == "ended" and ended["frames"] == len(frames), ended
    # The room subscriber in the other tab saw the same frames.
    watched = [f for f in res["watchFrames"] if f["session"] == started["session"]]
    assert [(f["frame"], f["key"]) for f in watched] == [(f["frame"], f["key"]) for f in frames]
    lat = latency(res)
    assert lat, ("no onset measured", res["onsets"], res["openArrivals"])
    report: dict[str, Any] = {"path": path, "latency_ms": lat, "frames": len(frames)}
    if path == "webrtc":
        assert res["tapped"] is True, "no RTCRtpScriptTransform: the page kept no packets"
    if path != "pcm":
        # The reference on the path's own bitstream (module docstring).
        sent_pk = sent_packets(path)
        assert len(sent_pk) == res["packets"] > 0, (len(sent_pk), res["packets"])
        if path == "webrtc":
            # One packet every 20 ms of RTP time, none left out (no DTX): the server's
            # decoder saw no timestamp gap to fill, and the reference fills none.
            steps = np.diff([p["rtpTimestamp"] for p in sent_pk]) % 2**32
            assert set(steps.tolist()) == {960}, np.unique(steps, return_counts=True)
        report["packets"] = len(sent_pk)
        report["same_bitstream"] = packet_reference(
            frames,
            [p["data"] for p in sent_pk],
            tmp_path,
            MAX_START_PACKETS if path == "webrtc" else 0,
        )
    if path == "opus":
        # Another encoding, aligned exactly: the audio that went into the page's encoder,
        # sample 0 the session's. (At the context's rate, 44.1 kHz in headless Chromium:
        # brought to 48 kHz first, as the encoder did.)
        sr, sent = wavfile.read(ARTIFACTS / "results" / "webrtc-opus-sent.wav")
        ref = reference_frames(to_48k(sent, sr), BITRATE, RATE, tmp_path)
        report.update(compare(frames, ref, 0), context_rate=sr)
    elif path == "webrtc":
        report.update(aligned_reference(frames, x48, tmp_path))
    (ARTIFACTS / "results" / f"latency-{path}.json").write_text(json.dumps(report))
    if path != "pcm":
        same = report["same_bitstream"]
        assert same["key_agreement"] >= KEY_AGREEMENT, report
        assert report["lip_corr"] >= MIN_LIP_CORR, report
        assert report["key_agreement"] >= MIN_KEY_AGREEMENT, report
