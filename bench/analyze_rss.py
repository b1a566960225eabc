"""Peak RSS of ``lipstream serve`` during one ``POST /v1/analyze``, against file length.

    python -m bench.analyze_rss [--minutes 1 10 30] [--filter streaming offline]
                                [--format json csv rhubarb-xml]
                                [--out bench/out/analyze_rss.json]

For each (filter, format, length) a fresh ``lipstream serve`` on a free loopback port
(``server.http_timeout_s`` raised so a 30-minute file has time; the body limit is the
default 64 MiB, which a 30-minute 16 kHz s16le WAV, 55 MiB, fits). After one small
warm-up request the idle RSS is read (``VmRSS``). Then the WAV (the looped natural
recording of training/corpus.py, 16 kHz mono s16le) is POSTed over a socket, and the
server's ``VmHWM`` (peak RSS, which the kernel tracks for the process) is read when the
response has arrived. Reported: idle, peak, peak − idle (the analysis' cost), the
body size and the response size. Goal: flat in the length, under 100 MiB
above idle at 30 minutes.

Only loopback; the server is killed (its process group) after each step, also on
error. Memory, not time, is the measure, so a busy machine changes little.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.io import wavfile

REPO_ROOT = Path(__file__).resolve().parent.parent
SR = 16000


def status_kib(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"no {field} for pid {pid}")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def audio(minutes: float) -> bytes:
    from training.corpus import load_corpus

    utt = {u.id: u for u in load_corpus("natural")}["nat-mfa-acoustic_corpus"]
    x, sr = utt.read()
    assert sr == SR, sr
    pcm = np.clip(np.round(x * 32768.0), -32768, 32767).astype("<i2")
    n = int(minutes * 60 * SR)
    buf = io.BytesIO()
    wavfile.write(buf, SR, np.resize(pcm, n))
    return buf.getvalue()


def post(port: int, query: str, body: bytes, timeout: float) -> tuple[int, int]:
    req = urllib.request.Request(
        f"http://127.0.0.1:{port}/v1/analyze{query}", data=body, method="POST"
    )
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, len(r.read())
    except urllib.error.HTTPError as e:
        return e.code, len(e.read())


def step(minutes: float, filt: str, fmt: str) -> dict[str, Any]:
    body = audio(minutes)
    port = free_port()
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT / "service"), env.get("PYTHONPATH", "")])
    env["LIPSTREAM_SERVER_HTTP_TIMEOUT_S"] = "3600"
    srv = subprocess.Popen(
        [sys.executable, "-m", "lipstream.cli", "serve", "--port", str(port)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1):
                    break
            except OSError:
                if time.monotonic() > deadline or srv.poll() is not None:
                    raise RuntimeError("lipstream serve did not come up") from None
                time.sleep(0.1)
        post(port, f"?filter={filt}&format={fmt}", audio(0.05), 60)  # warm-up
        idle = status_kib(srv.pid, "VmRSS")
        t0 = time.monotonic()
        status, size = post(port, f"?filter={filt}&format={fmt}", body, 3600)
        wall = time.monotonic() - t0
        peak = status_kib(srv.pid, "VmHWM")
        return {
            "minutes": minutes,
            "filter": filt,
            "format": fmt,
            "status": status,
            "body_mib": round(len(body) / 2**20, 1),
            "response_mib": round(size / 2**20, 1),
            "idle_mib": round(idle / 1024, 1),
            "peak_mib": round(peak / 1024, 1),
            "above_idle_mib": round((peak - idle) / 1024, 1),
            "wall_s": round(wall, 1),
        }
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(srv.pid, signal.SIGKILL)
        srv.wait(10)


def markdown(rows: Sequence[dict[str, Any]]) -> str:
    head = (
        "| filter | format | minutes | body MiB | response MiB | idle MiB | peak MiB "
        "| peak − idle MiB |"
    )
    lines = [head, "|" + " --- |" * 8]
    for r in rows:
        lines.append(
            f"| {r['filter']} | {r['format']} | {r['minutes']:g} | {r['body_mib']} "
            f"| {r['response_mib']} | {r['idle_mib']} | {r['peak_mib']} | {r['above_idle_mib']} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[1, 10, 30])
    ap.add_argument("--filter", nargs="+", default=["streaming"])
    ap.add_argument("--format", nargs="+", default=["json"])
    ap.add_argument("--out", default=str(REPO_ROOT / "bench" / "out" / "analyze_rss.json"))
    args = ap.parse_args(argv)
    rows = []
    for filt in args.filter:
        for fmt in args.format:
            for m in args.minutes:
                r = step(m, filt, fmt)
                print(json.dumps(r), flush=True)
                if r["status"] != 200:
                    print(f"analysis failed with HTTP {r['status']}", file=sys.stderr)
                    return 1
                rows.append(r)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(rows, indent=1))
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
