"""WebRTC (WHIP) and Opus ingest against the WebSocket PCM path: bandwidth, server CPU,
browser capture → frame latency, and how much Opus itself moves the keys.

    python -m bench.webrtc [--clients 1 20 50] [--seconds 10] [--latency-runs 2]
                           [--skip-cpu] [--skip-latency] [--out bench/out/webrtc.json]

1. **Bandwidth per session**, client → server, over 10 s of speech (espeak-ng, the test
   sentence looped): the bytes each path puts on the network above IP. WebSocket PCM
   (16 kHz s16le, 100 ms messages) and Opus (20 ms packets from libopus through PyAV at
   24 and 32 kbit/s, one per message): message bytes plus the WebSocket frame header
   the client sends (2 + 2 + 4 mask bytes for PCM, 2 + 4 for a packet under 126 bytes);
   TCP/IP headers (40 bytes a segment, one segment per message here) are added in their
   own column. WebRTC (``lipstream.whip_client`` at 24 and 32 kbit/s): the UDP payload
   bytes and datagrams of the selected ICE pair, counted by aioice (SRTP with its RTP
   header and auth tag, RTCP, DTLS/SCTP for the data channel, STUN consent checks),
   plus 28 bytes of IP/UDP header a datagram in their own column.
2. **Server CPU per session-second** at N = 1, 20, 50 concurrent publishers, each
   sending ``--seconds`` of that speech in real time: a fresh ``lipstream serve`` (this
   checkout, default settings but the session limits), N clients in this process, the
   server's utime + stime (``/proc/<pid>/stat``) over the run divided by the audio
   seconds it analysed (``lipstream_audio_seconds_total``): WebSocket PCM at 16 kHz,
   WHIP at 48 kHz (its default: Opus's rate) and at 16 kHz (``?sample_rate=16000``).
   The clients' own CPU is reported too: a client process near one core falls behind
   and the figure then measures fewer sessions than N. To tell a slow generator from
   a slow server, each run also reports: ``dropped_s`` (WHIP audio the server shed,
   more than 2 s behind: ``lipstream_webrtc_dropped_seconds_total``); the server's
   audio seconds, active WebRTC sessions, dropped seconds and event-loop lag p99
   sampled once a second (``server_samples``); ``server_runq_wait`` and
   ``client_runq_wait``, the share of the wall time each process's main thread (its
   event loop) was runnable but waiting for a CPU (``/proc/<pid>/schedstat``: the
   other jobs on the machine); the 1-minute load average before and after; and under
   ``generator`` the client process's own loop lag (a 5 ms timer, as bench/load.py's
   generators check themselves), each packet's send lag against its real-time
   schedule, and the median/min/max over the clients of the time (s from the start)
   of each step: POST sent and answered, connected, channel open, first and last
   packet, last frame, DELETE sent and answered, ``ended``.
3. **Capture → frame latency in Chromium**, by ``clients/js/test/e2e/webrtc.mjs`` (the
   browser test's driver) on each path: the page stamps each speech onset as its capture
   worklet sees it (after ≥ 0.5 s of quiet) and the first open frame after ≥ 12 closed
   ones as it arrives (the data channel, or the WebSocket); the latency of an onset is
   the difference. Three onsets a run (the sentence three times with 1.5 s pauses).
   The same stamps on every path, so the paths compare; the absolute figure includes
   the engine's look-ahead (78 ms at 24 fps) and whether the frame that opens is the
   first after the onset.
4. **Opus and the keys**: the keys of ``lipstream analyze`` for the same speech through
   opusenc at 32 kbit/s against 31 kbit/s, and shifted by 1 and 2 ms: how much of the
   browser tests' key disagreement (tests/e2e/test_browser_webrtc.py) is the engine's
   sensitivity to the codec rather than the transport.

The machine has 2 cores shared with other engineers' jobs: timings were measured under
contention (say so when quoting them).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
from scipy.io import wavfile
from scipy.signal import resample_poly

from bench.cost import QUIET, free_port, lipstream_cmd, machine, proc_cpu
from bench.load import metric, scrape, server_environ

REPO = Path(__file__).resolve().parents[1]
JS = REPO / "clients" / "js"
SENTENCE = "Bob made a map of the bay. Please, pass me the paper plates."


def git_commit() -> str:
    r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True)
    dirty = subprocess.run(["git", "status", "--porcelain"], cwd=REPO, capture_output=True)
    return r.stdout.decode().strip() + ("+dirty" if dirty.stdout.strip() else "")


def sentence_48k(tmp: Path) -> np.ndarray:
    """The sentence (espeak-ng), 48 kHz int16."""
    out = tmp / "s.wav"
    subprocess.run(["espeak-ng", "-v", "en-us", "-w", str(out), SENTENCE], check=True)
    sr, x = wavfile.read(out)
    g = np.gcd(48000, sr)
    y = resample_poly(x.astype(np.float64), 48000 // g, sr // g)
    return np.clip(np.round(y), -32768, 32767).astype(np.int16)


def speech_48k(seconds: float, tmp: Path) -> np.ndarray:
    """The sentence looped to ``seconds``."""
    y = sentence_48k(tmp)
    n = int(seconds * 48000)
    return np.tile(y, n // y.size + 1)[:n]


def to_16k(x48: np.ndarray) -> np.ndarray:
    return np.clip(np.round(resample_poly(x48.astype(np.float64), 1, 3)), -32768, 32767).astype(
        np.int16
    )


# ----------------------------------------------------------------------------- bandwidth


def ws_header(n: int) -> int:
    """Bytes of a client's WebSocket frame header for an ``n``-byte message (masked)."""
    return 2 + (2 if 126 <= n < 65536 else 8 if n >= 65536 else 0) + 4


def bandwidth(x48: np.ndarray, seconds: float) -> list[dict[str, Any]]:
    from lipstream.whip_client import encode_opus

    rows = []
    pcm = to_16k(x48).tobytes()
    msgs = [pcm[i : i + 3200] for i in range(0, len(pcm), 3200)]
    payload = sum(len(m) + ws_header(len(m)) for m in msgs)
    rows.append(
        {
            "path": "WebSocket PCM 16 kHz s16le, 100 ms messages",
            "kbit_s": payload * 8 / seconds / 1000,
            "packets_s": len(msgs) / seconds,
            "with_ip_kbit_s": (payload + 40 * len(msgs)) * 8 / seconds / 1000,
        }
    )
    for br in (24000, 32000):
        pk = encode_opus(x48, br)
        payload = sum(len(p) + ws_header(len(p)) for p in pk)
        rows.append(
            {
                "path": f"WebSocket Opus {br // 1000} kbit/s, 20 ms packets",
                "kbit_s": payload * 8 / seconds / 1000,
                "packets_s": len(pk) / seconds,
                "with_ip_kbit_s": (payload + 40 * len(pk)) * 8 / seconds / 1000,
            }
        )
    for br in (24000, 32000):
        udp = asyncio.run(_whip_once(x48, br))
        rows.append(
            {
                "path": f"WebRTC (WHIP) Opus {br // 1000} kbit/s, 20 ms packets",
                "kbit_s": udp["bytes_sent"] * 8 / seconds / 1000,
                "packets_s": udp["packets_sent"] / seconds,
                "with_ip_kbit_s": (udp["bytes_sent"] + 28 * udp["packets_sent"])
                * 8
                / seconds
                / 1000,
                "down_kbit_s": udp["bytes_received"] * 8 / seconds / 1000,
            }
        )
    return rows


async def _whip_once(x48: np.ndarray, bitrate: int) -> dict[str, int]:
    from lipstream.config import Config
    from lipstream.server.app import running
    from lipstream.whip_client import publish

    cfg = Config().with_(server={"host": "127.0.0.1", "port": 0})
    async with running(cfg) as app:
        r = await publish(f"http://127.0.0.1:{app.port}/v1/whip", x48, bitrate=bitrate)
    return r.udp


# ----------------------------------------------------------------------------- CPU


def start_server(n: int) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    srv = subprocess.Popen(
        [*lipstream_cmd(), "serve", "--host", "127.0.0.1", "--port", str(port), *QUIET],
        env=server_environ(n),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while True:
        try:
            with urllib.request.urlopen(base + "/healthz", timeout=2):
                return srv, base
        except OSError:
            if time.monotonic() > deadline or srv.poll() is not None:
                srv.kill()
                raise RuntimeError("lipstream serve did not start") from None
            time.sleep(0.1)


async def _own_lag(stop: asyncio.Event, period: float = 0.005) -> list[float]:
    """How late (ms) this process's loop woke a ``period`` timer until ``stop`` (as
    bench/load.py's generators check themselves)."""
    late: list[float] = []
    while not stop.is_set():
        t = time.monotonic()
        await asyncio.sleep(period)
        late.append((time.monotonic() - t - period) * 1000.0)
    return late


async def _clients(path: str, n: int, base: str, x48: np.ndarray) -> dict[str, Any]:
    """N publishers at once; for WHIP each one's timeline (s from the run's start) and
    this process's own lag (its event loop; each packet against its schedule)."""
    from lipstream import client, whip_client

    ws = base.replace("http://", "ws://")
    x16 = to_16k(x48)
    results: list[Any] = [None] * n
    errors: list[str] = []
    # Encoded once, before the clock starts: encoding in each client blocked this
    # process's loop for seconds at N = 20 (every client's packets late).
    packets = whip_client.stream_packets(x48, 32000) if path != "ws-pcm" else None

    async def one(i: int) -> None:
        await asyncio.sleep(0.02 * i)  # spread the starts (and their phases) over 20 ms
        try:
            if path == "ws-pcm":
                await client.stream_samples(ws, x16, 16000, realtime=True)
            else:
                rate = "16000" if path == "whip-16k" else "48000"
                results[i] = whip_client.WhipResult()
                await whip_client.publish(
                    base + "/v1/whip",
                    x48,
                    bitrate=32000,
                    settings={"sample_rate": rate},
                    timeout=60,
                    result=results[i],
                    packets=packets,
                )
        except Exception as e:  # reported, not raised: the timeline says where it stuck
            errors.append(f"client {i}: {type(e).__name__}: {e}")

    t0 = time.monotonic()
    stop = asyncio.Event()
    own = asyncio.ensure_future(_own_lag(stop))
    await asyncio.gather(*(one(i) for i in range(n)))
    stop.set()
    own_lag = await own
    out: dict[str, Any] = {
        "errors": errors,
        "own_lag_p99_ms": _q(own_lag, 99),
        "own_lag_max_ms": max(own_lag, default=float("nan")),
    }
    done = [r for r in results if r is not None]
    if done:
        steps = ("offer", "answer", "connected", "open", "first_packet", "last_packet")
        steps += ("delete", "deleted", "ended")
        tl: dict[str, list[float]] = {k: [] for k in (*steps, "last_frame")}
        lag: list[float] = []
        for r in done:
            for k in steps:
                if k in r.times:
                    tl[k].append(r.times[k] - t0)
            lag += [1000.0 * x for x in r.send_lag]
            if r.arrived:
                tl["last_frame"].append(r.arrived[-1] - t0)
        out["timeline_s"] = {
            k: {"min": min(v), "median": float(np.median(v)), "max": max(v), "n": len(v)}
            for k, v in tl.items()
            if v
        }
        out["send_lag_p99_ms"] = _q(lag, 99)
        out["send_lag_max_ms"] = max(lag, default=float("nan"))
        out["post_s"] = _spread(
            [r.times["answer"] - r.times["offer"] for r in done if "answer" in r.times]
        )
        out["delete_s"] = _spread(
            [r.times["deleted"] - r.times["delete"] for r in done if "deleted" in r.times]
        )
    return out


def _q(xs: list[float], p: float) -> float:
    return float(np.percentile(xs, p)) if xs else float("nan")


def _spread(xs: list[float]) -> dict[str, float]:
    if not xs:
        return {}
    return {"median": float(np.median(xs)), "p90": _q(xs, 90), "max": max(xs)}


class Sampler:
    """The server's own account once a second, from a thread (not the loop's executor):
    audio seconds analysed (WebRTC and live), WebRTC sessions active, dropped seconds,
    and the p99 of its event-loop lag over each second."""

    def __init__(self, base: str) -> None:
        import threading

        self.base = base
        self.rows: list[dict[str, float]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Sampler:
        self._t0 = time.monotonic()
        self._t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join(15)

    def _run(self) -> None:
        from bench.load import LAG, buckets, hist_quantile

        prev: dict[str, float] | None = None
        while not self._stop.wait(1.0):
            try:
                m = scrape(self.base)
            except OSError:
                continue
            row = {
                "t": round(time.monotonic() - self._t0, 2),
                "audio_s": metric(m, "lipstream_audio_seconds_total"),
                "webrtc_active": metric(m, "lipstream_webrtc_sessions_active"),
                "dropped_s": metric(m, "lipstream_webrtc_dropped_seconds_total"),
            }
            if prev is not None:
                b0, b1 = buckets(prev, LAG), buckets(m, LAG)
                row["loop_lag_p99_ms"] = (
                    1000.0 * hist_quantile(b0, b1, 0.99) if b1 and b0 else float("nan")
                )
            prev = m
            self.rows.append(row)


def run_delay(pid: int) -> float:
    """Seconds the process's main thread (its event loop) has spent runnable but
    waiting for a CPU (``/proc/<pid>/schedstat``, field 2): time lost to the other
    jobs on the machine rather than to its own work."""
    with open(f"/proc/{pid}/schedstat") as f:
        return int(f.read().split()[1]) / 1e9


def cpu_run(path: str, n: int, x48: np.ndarray) -> dict[str, Any]:
    srv, base = start_server(n)
    try:
        asyncio.run(_clients(path, 1, base, x48[:48000]))  # warm: first session's imports
        m0, c0, t0 = scrape(base), proc_cpu(srv.pid), time.monotonic()
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        load0 = os.getloadavg()[0]
        w0 = (run_delay(srv.pid), run_delay(os.getpid()))
        with Sampler(base) as sampler:
            gen = asyncio.run(_clients(path, n, base, x48))
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        m1, c1, t1 = scrape(base), proc_cpu(srv.pid), time.monotonic()
        load1 = os.getloadavg()[0]
        w1 = (run_delay(srv.pid), run_delay(os.getpid()))
    finally:
        srv.terminate()
        srv.wait(30)
    source = "live" if path == "ws-pcm" else "webrtc"
    key = f'lipstream_audio_seconds_total{{source="{source}"}}'
    audio = metric(m1, key) - metric(m0, key)
    client_cpu = (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)
    drop = "lipstream_webrtc_dropped_seconds_total"
    return {
        "path": path,
        "n": n,
        "audio_s": audio,
        "server_cpu_s": c1 - c0,
        "ms_per_session_s": 1000 * (c1 - c0) / audio if audio else float("nan"),
        "server_cores": (c1 - c0) / (t1 - t0),
        "client_cpu_s": client_cpu,
        "client_cores": client_cpu / (t1 - t0),
        "wall_s": t1 - t0,
        "dropped_s": metric(m1, drop) - metric(m0, drop),
        "loadavg_1m": [load0, load1],
        # share of the wall time each main thread waited for a CPU it was ready for
        "server_runq_wait": (w1[0] - w0[0]) / (t1 - t0),
        "client_runq_wait": (w1[1] - w0[1]) / (t1 - t0),
        "generator": gen,
        "server_samples": sampler.rows,
    }


# ----------------------------------------------------------------------------- latency


def latency_runs(runs: int, tmp: Path) -> dict[str, Any]:
    y = sentence_48k(tmp)
    gap = np.zeros(72000, np.int16)  # 1.5 s
    z = np.concatenate([gap, *[np.concatenate([y, gap]) for _ in range(3)]])
    wav = tmp / "speech3-48k.wav"
    wavfile.write(wav, 48000, z)
    srv, base = start_server(8)
    node = shutil.which("node")
    assert node, "node is needed for the browser latency"
    out: dict[str, Any] = {}
    try:
        for path in ("pcm", "opus", "webrtc"):
            lat: list[float] = []
            for _ in range(runs):
                res_dir = tmp / "res"
                cmd = [node, str(JS / "test" / "e2e" / "webrtc.mjs"), "--out", str(res_dir)]
                cmd += ["--artifacts", str(tmp), "--base", base, "--wav", str(wav)]
                cmd += ["--duration", f"{z.size / 48000:.2f}", "--path", path]
                subprocess.run(cmd, cwd=JS, check=True, capture_output=True, timeout=300)
                res = json.loads((res_dir / f"webrtc-{path}.json").read_text())
                for t in res["onsets"]:
                    after = [a for a in res["openArrivals"] if a > t]
                    if after:
                        lat.append(after[0] - t)
            out[path] = {
                "latency_ms": lat,
                "median_ms": float(np.median(lat)) if lat else None,
                "max_ms": float(np.max(lat)) if lat else None,
            }
    finally:
        srv.terminate()
        srv.wait(30)
    return out


# ----------------------------------------------------------------------------- sensitivity


def sensitivity(x48: np.ndarray, tmp: Path) -> dict[str, float]:
    from lipstream.files import analyze_file

    def keys(x: np.ndarray, kbit: int) -> np.ndarray:
        src, coded, dec = tmp / "k.wav", tmp / "k.opus", tmp / "kd.wav"
        wavfile.write(src, 48000, x)
        subprocess.run(["opusenc", "--quiet", "--bitrate", str(kbit), src, coded], check=True)
        subprocess.run(["opusdec", "--quiet", "--rate", "48000", coded, dec], check=True)
        return np.array([f["key"] for f in json.loads(analyze_file(str(dec)))["frames"]])

    def agree(a: np.ndarray, b: np.ndarray) -> float:
        n = min(a.size, b.size)
        return float(np.mean(a[:n] == b[:n]))

    base = keys(x48, 32)
    return {
        "31_vs_32_kbit": agree(keys(x48, 31), base),
        "24_vs_32_kbit": agree(keys(x48, 24), base),
        "shift_1ms": agree(keys(np.concatenate([np.zeros(48, np.int16), x48]), 32), base),
        "shift_2ms": agree(keys(np.concatenate([np.zeros(96, np.int16), x48]), 32), base),
        "pcm_vs_opus32": agree(
            np.array(
                [
                    f["key"]
                    for f in json.loads(analyze_file(str(_write(tmp / "p.wav", x48))))["frames"]
                ]
            ),
            base,
        ),
    }


def _write(path: Path, x: np.ndarray) -> Path:
    wavfile.write(path, 48000, x)
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", type=int, nargs="+", default=[1, 20, 50])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--latency-runs", type=int, default=2)
    ap.add_argument("--skip-cpu", action="store_true")
    ap.add_argument("--skip-latency", action="store_true")
    ap.add_argument("--out", default=str(REPO / "bench" / "out" / "webrtc.json"))
    args = ap.parse_args()
    report: dict[str, Any] = {"commit": git_commit(), "machine": machine(), "argv": sys.argv}
    with tempfile.TemporaryDirectory() as t:
        tmp = Path(t)
        x48 = speech_48k(args.seconds, tmp)
        report["bandwidth"] = bandwidth(x48, args.seconds)
        print(json.dumps(report["bandwidth"], indent=1), flush=True)
        report["sensitivity"] = sensitivity(x48, tmp)
        print(json.dumps(report["sensitivity"]), flush=True)
        if not args.skip_cpu:
            report["cpu"] = []
            for n in args.clients:
                for path in ("ws-pcm", "whip-48k", "whip-16k"):
                    row = cpu_run(path, n, x48)
                    report["cpu"].append(row)
                    print(json.dumps(row), flush=True)
        if not args.skip_latency:
            report["latency"] = latency_runs(args.latency_runs, tmp)
            print(json.dumps(report["latency"]), flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
