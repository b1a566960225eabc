"""Soak: publishers, subscribers, a Redis stall and bad clients, mixed, for ≥ 10 minutes.

    python -m bench.soak [--minutes 10] [--publishers 8] [--subscribers 2] [--workers 2]
                         [--stall-at 0.5] [--stall-ms 6000] [--out bench/out/soak.json]

One ``redis-server`` (its own temporary directory, a free loopback port) and one
``lipstream serve --workers N --broker redis://…``, both in their own process groups and
killed at the end (also on error or Ctrl-C). In this process, on one event loop:

* ``--publishers`` publishers, each in its own room, stream the looped natural recording
  (training/corpus.py, 16 kHz s16le) in 100 ms messages paced at real time, in sessions of
  60 s, one after another, for the whole run. For every frame they get, the latency is
  its arrival minus the send time of the message that completed the audio the frame
  needs (its ``sample`` + the session's ``latency_samples``): the end-to-end delay a
  live client sees (p50/p99 reported).
* ``--subscribers`` subscribers per room, reading flat out (so they keep up), count
  every frame of every session against what its publisher got: ``lost`` (missing and
  not announced by a ``dropped`` notice: goal 0), ``announced`` (covered by ``dropped``,
  which only the Redis stall may cause), ``ended`` missing.
* at ``--stall-at`` (fraction of the run) ``CLIENT PAUSE <stall-ms> WRITE`` on Redis (a
  failover); the run reports whether ``/readyz`` said ``"broker":"down"`` and when
  every publisher's room delivered again.
* bad clients, one every 2 s in turn: malformed JSON, an oversize text message, a flood
  of 1-sample audio messages (until ``rate_limited``), a POST of a non-WAV body, a POST
  that withholds its body (the analysis deadline), a 300-character path, a subscriber
  that sends something. Each must get its documented answer; the count of surprises is
  reported.
* every 10 s the server's RSS (supervisor + workers, from ``/proc``); the slope is a
  least-squares fit over the run after the first 2 minutes (MiB per minute).

Everything is bounded (connect and receive timeouts, the run length) and loopback only.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

REPO_ROOT = Path(__file__).resolve().parent.parent
SR = 16000
CHUNK = 1600  # 100 ms
SESSION_S = 60.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def corpus_pcm() -> np.ndarray:
    from training.corpus import load_corpus

    x, sr = {u.id: u for u in load_corpus("natural")}["nat-mfa-acoustic_corpus"].read()
    assert sr == SR
    return np.clip(np.round(x * 32768.0), -32768, 32767).astype("<i2")


def tree_rss_kib(pid: int) -> int:
    """VmRSS of ``pid`` and its children (the workers)."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
            for t in Path(f"/proc/{p}/task").iterdir():
                kids = (t / "children").read_text().split()
                todo += [int(k) for k in kids]
    return total


@dataclass
class Stats:
    latencies: list[float] = field(default_factory=list)
    #: session id → frames the publisher got
    published: dict[str, int] = field(default_factory=dict)
    #: session id → (room, monotonic time of its ``started``)
    began: dict[str, tuple[str, float]] = field(default_factory=dict)
    #: (subscriber, session) → [frames received, frames announced dropped, ended seen]
    received: dict[tuple[int, str], list[int]] = field(default_factory=dict)
    bad_ok: int = 0
    bad_surprises: list[str] = field(default_factory=list)
    rss: list[tuple[float, int]] = field(default_factory=list)
    readyz: list[tuple[float, str]] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)


async def publisher(url: str, room: str, pcm: np.ndarray, until: float, st: Stats) -> None:
    offset = 0
    while time.monotonic() < until - SESSION_S / 4:
        try:
            async with connect(f"{url}/v1/publish?room={room}", open_timeout=10) as ws:
                await ws.send(json.dumps({"type": "start", "v": 1, "sample_rate": SR}))
                started = json.loads(await ws.recv())
                lat = int(started["latency_samples"])
                sid = started["session"]
                st.began[sid] = (room, time.monotonic())
                sent_at: list[float] = []
                frames = 0

                async def receive(lat: int = lat, sent_at: list[float] = sent_at) -> None:
                    nonlocal frames
                    import msgpack

                    async for m in ws:
                        if isinstance(m, bytes):
                            d = msgpack.unpackb(m)
                            frames += 1
                            k = min((int(d["sample"]) + lat) // CHUNK, len(sent_at) - 1)
                            st.latencies.append(time.monotonic() - sent_at[k])
                        elif json.loads(m)["type"] == "ended":
                            return

                rx = asyncio.create_task(receive())
                t0 = time.monotonic()
                n = int(SESSION_S * SR / CHUNK)
                for i in range(n):
                    await asyncio.sleep(max(0.0, t0 + i * CHUNK / SR - time.monotonic()))
                    a = offset % (pcm.size - CHUNK)
                    sent_at.append(time.monotonic())
                    await ws.send(pcm[a : a + CHUNK].tobytes())
                    offset += CHUNK
                await ws.send(json.dumps({"type": "end"}))
                await asyncio.wait_for(rx, 30)
                st.published[sid] = frames
        except (OSError, ConnectionClosed, TimeoutError, KeyError) as exc:
            st.errors.append(f"publisher {room}: {type(exc).__name__}: {exc}")
            await asyncio.sleep(1.0)


async def subscriber(url: str, room: str, ident: int, until: float, st: Stats) -> None:
    import msgpack

    while time.monotonic() < until:
        try:
            async with connect(f"{url}/v1/subscribe?room={room}", open_timeout=10) as ws:
                await ws.recv()  # subscribed
                # A ``dropped`` notice stands just before the next message: it counts for
                # that message's session (whose messages, its ``started`` too, were lost).
                pending = 0
                while time.monotonic() < until + 40:
                    m = await asyncio.wait_for(ws.recv(), until + 40 - time.monotonic())
                    d = msgpack.unpackb(m) if isinstance(m, bytes) else json.loads(m)
                    if d["type"] == "dropped":
                        pending += d["count"]
                        continue
                    row = st.received.setdefault((ident, d["session"]), [0, 0, 0])
                    row[1] += pending
                    pending = 0
                    if d["type"] == "mouth":
                        row[0] += 1
                    elif d["type"] == "ended":
                        row[2] = 1
                        if time.monotonic() > until:
                            return
        except (OSError, ConnectionClosed, TimeoutError) as exc:
            st.errors.append(f"subscriber {ident}: {type(exc).__name__}")
            await asyncio.sleep(1.0)


async def raw_http(port: int, request: bytes, timeout: float = 40.0) -> bytes:
    r, w = await asyncio.open_connection("127.0.0.1", port)
    try:
        w.write(request)
        await w.drain()
        return await asyncio.wait_for(r.read(), timeout)
    finally:
        w.close()


async def bad_client(kind: int, port: int) -> str | None:
    """One misbehaving client; None if it got its documented answer, else what it got."""
    url = f"ws://127.0.0.1:{port}"
    if kind == 0:  # malformed JSON
        async with connect(f"{url}/v1/publish") as ws:
            await ws.send("{nope")
            got = json.loads(await ws.recv())
        return None if got.get("code") == "malformed" else str(got)
    if kind == 1:  # an oversize text message
        async with connect(f"{url}/v1/publish", max_size=None) as ws:
            await ws.send("x" * 10_000)
            got = json.loads(await ws.recv())
        return None if got.get("code") == "too_big" else str(got)
    if kind == 2:  # a flood of tiny audio messages
        async with connect(f"{url}/v1/publish") as ws:
            await ws.send(json.dumps({"type": "start", "v": 1, "sample_rate": SR}))
            await ws.recv()
            with contextlib.suppress(ConnectionClosed):
                for _ in range(5000):
                    await ws.send(b"\x00\x00")
            msgs = []
            with contextlib.suppress(ConnectionClosed, TimeoutError):
                while True:
                    msgs.append(await asyncio.wait_for(ws.recv(), 10))
        codes = [json.loads(m).get("code") for m in msgs if isinstance(m, str)]
        # rate_limited, or (a busy server reads slower than the limit) no error at all
        return None if set(codes) <= {"rate_limited", None} else str(codes[-3:])
    if kind == 3:  # not a WAV
        raw = await raw_http(
            port, b"POST /v1/analyze HTTP/1.1\r\nHost: x\r\nContent-Length: 11\r\n\r\nhello world"
        )
        return None if b" 400 " in raw[:20] and b"bad_audio" in raw else raw[:120].decode()
    if kind == 4:  # a body withheld: the deadline answers 503 timeout
        raw = await raw_http(
            port, b"POST /v1/analyze HTTP/1.1\r\nHost: x\r\nContent-Length: 100000\r\n\r\nRIFF"
        )
        return None if b" 503 " in raw[:20] else raw[:120].decode()
    if kind == 5:  # a 300-character path
        raw = await raw_http(port, b"GET /" + b"a" * 300 + b" HTTP/1.1\r\nHost: x\r\n\r\n")
        return None if b" 404 " in raw[:20] else raw[:120].decode()
    async with connect(f"{url}/v1/subscribe?room=bad") as ws:  # a subscriber that talks
        await ws.recv()
        await ws.send("hi")
        got = json.loads(await ws.recv())
    return None if got.get("code") == "bad_state" else str(got)


async def bad_clients(port: int, until: float, st: Stats) -> None:
    kind = 0
    while time.monotonic() < until:
        try:
            surprise = await asyncio.wait_for(bad_client(kind % 7, port), 60)
        except Exception as exc:
            surprise = f"{type(exc).__name__}: {exc}"
        if surprise is None:
            st.bad_ok += 1
        else:
            st.bad_surprises.append(f"kind {kind % 7}: {surprise[:200]}")
        kind += 1
        await asyncio.sleep(2.0)


async def watch(port: int, pid: int, until: float, st: Stats) -> None:
    t0 = time.monotonic()
    last_rss = -1e9
    while time.monotonic() < until:
        now = time.monotonic()
        if now - last_rss >= 10.0:
            st.rss.append((now - t0, tree_rss_kib(pid)))
            last_rss = now
        with contextlib.suppress(OSError, ValueError):
            body = await asyncio.to_thread(
                lambda: urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=5).read()
            )
            st.readyz.append((now - t0, json.loads(body)["broker"]))
        await asyncio.sleep(0.5)


async def run(args: argparse.Namespace, port: int, redis_port: int, pid: int) -> dict[str, Any]:
    st = Stats()
    pcm = corpus_pcm()
    url = f"ws://127.0.0.1:{port}"
    t0 = time.monotonic()
    until = t0 + args.minutes * 60
    tasks = [asyncio.create_task(watch(port, pid, until, st))]
    for p in range(args.publishers):
        for s in range(args.subscribers):
            tasks.append(asyncio.create_task(subscriber(url, f"soak{p}", p * 100 + s, until, st)))
    await asyncio.sleep(2.0)
    for p in range(args.publishers):
        tasks.append(asyncio.create_task(publisher(url, f"soak{p}", pcm, until, st)))
    tasks.append(asyncio.create_task(bad_clients(port, until, st)))
    await asyncio.sleep(max(0.0, t0 + args.stall_at * args.minutes * 60 - time.monotonic()))
    stall_t = time.monotonic() - t0
    await asyncio.to_thread(
        subprocess.run,
        ["redis-cli", "-p", str(redis_port), "CLIENT", "PAUSE", str(args.stall_ms), "WRITE"],
        check=True,
        capture_output=True,
    )
    await asyncio.wait(tasks, timeout=args.minutes * 60 + 120)
    for t in tasks:
        t.cancel()
    return summarise(st, stall_t, t0)


def summarise(st: Stats, stall_t: float, t0: float = 0.0) -> dict[str, Any]:
    lost = announced = no_end = 0
    checked = 0
    #: where the unannounced losses are: subscriber, room, session start (s into the run)
    lost_detail: list[dict[str, Any]] = []
    for (ident, sid), (got, dropped, ended) in st.received.items():
        if sid not in st.published:
            continue  # joined mid-session or the run ended first
        checked += 1
        missing = st.published[sid] - got
        # a notice counts messages: a lost ``started`` is one of them
        announced += min(dropped, max(missing, 0))
        lost += max(missing - dropped, 0)
        if missing > dropped:
            room, began = st.began.get(sid, ("?", t0))
            lost_detail.append(
                {
                    **{"subscriber": ident, "room": room, "session_start_s": round(began - t0, 1)},
                    **{"published": st.published[sid], "received": got, "announced": dropped},
                }
            )
        no_end += 1 - ended
    rss = [(t, kib) for t, kib in st.rss if t >= 120.0] or st.rss
    slope = 0.0
    if len(rss) >= 2:
        ts = np.array([t / 60 for t, _ in rss])
        ms = np.array([k / 1024 for _, k in rss])
        slope = float(np.polyfit(ts, ms, 1)[0])
    down = [t for t, b in st.readyz if b == "down" and t >= stall_t]
    lat = np.array(st.latencies) * 1000 if st.latencies else np.zeros(1)
    return {
        "sessions_published": len(st.published),
        "subscriptions_checked": checked,
        "frames_published": int(sum(st.published.values())),
        "frames_lost_unannounced": lost,
        "frames_announced_dropped": announced,
        "lost_detail": lost_detail[:40],
        "ended_missing": no_end,
        "latency_ms_p50": round(float(np.percentile(lat, 50)), 2),
        "latency_ms_p99": round(float(np.percentile(lat, 99)), 2),
        "rss_mib_start": round(st.rss[0][1] / 1024, 1) if st.rss else None,
        "rss_mib_end": round(st.rss[-1][1] / 1024, 1) if st.rss else None,
        "rss_slope_mib_per_min": round(slope, 3),
        "stall_at_s": round(stall_t, 1),
        "readyz_down_seen_s": [round(min(down), 1), round(max(down), 1)] if down else None,
        "bad_clients_ok": st.bad_ok,
        "bad_client_surprises": st.bad_surprises,
        "client_errors": st.errors[:20],
    }


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--publishers", type=int, default=8)
    ap.add_argument("--subscribers", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--stall-at", type=float, default=0.5)
    ap.add_argument("--stall-ms", type=int, default=6000)
    ap.add_argument("--out", default=str(REPO_ROOT / "bench" / "out" / "soak.json"))
    args = ap.parse_args(argv)
    redis_exe = shutil.which("redis-server")
    if redis_exe is None or shutil.which("redis-cli") is None:
        print("soak: redis-server and redis-cli are needed (Debian redis-server)", file=sys.stderr)
        return 2
    tmp = tempfile.mkdtemp(prefix="lipstream-soak-")
    redis_port, port = free_port(), free_port()
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT / "service"), env.get("PYTHONPATH", "")])
    env["LIPSTREAM_SERVER_HTTP_TIMEOUT_S"] = "5"  # the withheld body is answered sooner
    procs: list[subprocess.Popen[bytes]] = []
    try:
        procs.append(
            subprocess.Popen(
                [
                    *(redis_exe, "--port", str(redis_port), "--bind", "127.0.0.1"),
                    *("--dir", tmp, "--save", "", "--appendonly", "no"),
                ],
                stdout=subprocess.DEVNULL,
                start_new_session=True,
            )
        )
        srv = subprocess.Popen(
            [
                *(sys.executable, "-m", "lipstream.cli", "serve", "--port", str(port)),
                *("--workers", str(args.workers)),
                *("--broker", f"redis://127.0.0.1:{redis_port}/0", "--log-level", "warning"),
            ],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            start_new_session=True,
        )
        procs.append(srv)
        assert srv.stderr is not None
        ready, deadline = 0, time.monotonic() + 120
        while ready < args.workers:
            line = srv.stderr.readline().decode()
            if not line or time.monotonic() > deadline:
                raise RuntimeError("lipstream serve did not come up")
            if re.search("listening on", line):
                ready += 1
        # Keep reading its log (a full pipe would block the server); the tail is kept.
        tail: list[str] = []
        threading.Thread(
            target=lambda: [tail.append(x.decode()) for x in srv.stderr or []],  # type: ignore[func-returns-value]
            daemon=True,
        ).start()
        result = asyncio.run(run(args, port, redis_port, srv.pid))
    finally:
        for p in reversed(procs):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            with contextlib.suppress(Exception):
                p.wait(10)
        shutil.rmtree(tmp, ignore_errors=True)
    result["args"] = vars(args)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    ok = result["frames_lost_unannounced"] == 0 and not result["bad_client_surprises"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
