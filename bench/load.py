"""Load test: N real WebSocket publishers against one server process on one core.

    python -m bench.load [--clients 5 10 ... 1000] [--chunk-ms 100 20] [--engine real null]
                         [--repeats 3] [--mouths] [--seconds 25] [--warmup 4] [--generators 0]
                         [--nice 0] [--no-stop] [--server-env NAME=VALUE]
                         [--out bench/out/load.json]

For every chunk size and engine, N is ramped in the order given, ``--repeats`` times
(three by default); a ramp stops at the first N that fails (unless ``--no-stop``). The
*boundary* of a ramp is the largest N that passed before its first failure; the report
gives each ramp's boundary and their median. Each step is a fresh server:

1. The server on a free 127.0.0.1 port, its own process pinned to the first CPU of this
   process's affinity set (``os.sched_setaffinity`` before exec): ``lipstream serve``
   for ``--engine real``; for ``--engine null`` the same process code
   (``serve_process``) with the do-nothing engine of ``bench/null_engine.py`` (the real
   frame clock, latency and message sizes, no DSP), so that the two runs report the
   transport (sockets, websockets, protocol, the server's own Python) and the DSP apart.
   Its environment has no ``LIPSTREAM_*`` variable but ``limits.max_sessions`` /
   ``max_sessions_per_client`` raised to N + 16 (every client is 127.0.0.1) and those of
   ``--server-env``; the load generators keep this process's environment. One warm-up
   session of 1 s, then the idle RSS baseline.
2. Load-generator processes (``python -m bench.load --_generator``, on uvloop when it is
   installed), pinned to the remaining CPUs: ``--generators`` of them, or with 0 (the
   default) one per 100 clients and at least 2, each running its share of the N clients
   as asyncio websockets connections. All connect and get ``started`` first; then, from a common
   ``time.monotonic()`` instant t0 (CLOCK_MONOTONIC is system-wide), client i sends
   chunk k at t0 + φ_i + k·chunk_ms: real-time pace, each client at a random phase φ_i
   uniform in [0, chunk_ms), drawn from a seed that depends on N and the repeat (the
   same for both engines). Audio: the 26.7 s natural recording ``nat-mfa-acoustic_corpus``
   (training/corpus.py, 16 kHz s16le) looped, each generator starting at a different
   offset. After ``--seconds`` of audio: ``end``, wait for ``ended``. With ``--mouths`` the
   clients ask for one ``mouths`` message per chunk instead of one ``mouth`` per frame.
3. Every generator checks itself: it measures its own event-loop lag (how late a 5 ms
   timer wakes, through the window) and the parent its CPU use. A step where a generator
   lagged (p99 over 5 ms) or used more than 80 % of a core is **invalid**: its clients'
   latencies would include the generator's own queueing. An invalid step is reported,
   never counted as a pass or a failure, and ends its ramp (the boundary is then a lower
   bound, marked "≥"): run it again with more ``--generators`` or more CPUs.
4. The steady-state window is [t0 + warmup, t0 + seconds − 0.5]. At both ends the parent
   reads the server's ``/proc/<pid>/stat`` (utime + stime) and ``/metrics``:
   * CPU per session = ΔCPU / Δ``lipstream_audio_seconds_total{source="live"}``, i.e. ms
     of server CPU per second of audio of one session (all of the server process).
     Core use = ΔCPU / Δwall.
   * server p50/p99 from the ``lipstream_chunk_processing_seconds`` histogram deltas
     (linear inside a bucket; buckets 2.5 ms apart from 10 to 25 ms). That histogram times
     the protocol and engine work on a message after the server has read it, not the wait
     in the server's receive queue nor the send. So the clients also measure
   * client p50/p99: for every chunk sent in the window that decides ≥ 1 frame, the time
     from just before ``ws.send(chunk)`` to the arrival of the last ``mouth`` message
     that chunk decides. Which frames a chunk decides is known exactly: the engines are
     deterministic, so each generator runs the server's engine (real or null) over the
     same chunks beforehand and records how many frames each push returns. The share of
     latencies at or under each of ``LAT_BUCKETS_MS`` (1 ms apart from 10 to 25 ms) is
     kept too (``client_latency_cdf``).
   * event loop lag: p99 of ``lipstream_event_loop_lag_seconds`` (how late the server's
     loop woke a 100 ms timer), the queueing every message of every connection waits.
   * send lag: how late the generators sent chunks versus their schedule (p99): a
     generator that cannot keep up, or TCP back-pressure from a server that cannot.
   * drops: ``lipstream_dropped_frames_total``, frames received vs the frames the engine
     decides for the audio sent (``missing``), and errors (connect failures, ``error``
     messages, no ``ended``).
   * memory per session: (peak server VmRSS during the window − idle baseline) / N.
   * probe late: a trivial process on the server's CPU, same priority, sleeping 5 ms in a
     loop through the window: p99 / max of how late it woke (what the machine took).
   * server waiting for CPU: the share of the window the server's threads were runnable
     but not running (``/proc/<pid>/task/*/schedstat``): other processes on its core.
     ``--nice -10`` (root) gives the server and the generators priority over such jobs.
5. A valid step passes if client p99 ≤ 20 ms, server p99 ≤ 20 ms, send-lag p99 ≤ 20 ms,
   no drops, nothing missing and no errors.

The report: every step's row; the boundaries (each ramp's and the median) per chunk size
and engine; and per N run with both engines, the server CPU per session-second with the
real engine, with the null one (transport) and their difference (DSP), medians over the
repeats.

Everything is bounded: steps, clients, seconds, connect and end timeouts; the server and
the generators are killed (by process group) when a step ends, also on error or Ctrl-C.
Offline speed (``lipstream analyze``, ``POST /v1/analyze``) is ``bench/cost.py``'s.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.cost import QUIET, free_port, lipstream_cmd, machine, proc_cpu
from training.corpus import REPO_ROOT, load_corpus

SR = 16000
WAV_ID = "nat-mfa-acoustic_corpus"
OUT_DIR = REPO_ROOT / "bench" / "out"
LIMIT_MS = 20.0
RAMP = (5, 10, 15, 20, 25, 30, 40, 50, 70, 100, 140, 200, 300, 400, 500, 700, 1000)
ENGINES = ("real", "null")
#: A generator whose own event loop woke a 5 ms timer later than this (p99) invalidates
#: its step: its clients' latencies would include its own queueing.
GEN_LAG_LIMIT_MS = 5.0
#: ... and so does one that used more of a core than this.
GEN_CORE_LIMIT = 0.8
#: Clients per load-generator process when ``--generators 0`` (auto; at least 2).
CLIENTS_PER_GENERATOR = 100
#: Client latency buckets (ms): the share at or under each, 1 ms apart around 20 ms.
LAT_BUCKETS_MS = (
    1, 2, 5, 8, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20,
    21, 22, 23, 24, 25, 30, 40, 50, 100, 250, 1000,
)  # fmt: skip
HIST = "lipstream_chunk_processing_seconds"
STEPS = "lipstream_analysis_step_sessions"
LAG = "lipstream_event_loop_lag_seconds"


# --- audio and the exact chunk → frames map --------------------------------------------


def corpus_pcm() -> np.ndarray:
    """The looped recording as int16 (16 kHz mono)."""
    utts = {u.id: u for u in load_corpus("natural")}
    x, sr = utts[WAV_ID].read()
    if sr != SR:
        raise RuntimeError(f"{WAV_ID}: sample_rate={sr!r}, want {SR}")
    return np.clip(np.round(x * 32768.0), -32768, 32767).astype("<i2")


def stream_chunks(seconds: float, chunk_ms: int, offset_s: float) -> list[bytes]:
    """``seconds`` of the looped recording from ``offset_s``, cut in ``chunk_ms`` messages."""
    x = corpus_pcm()
    n = round(seconds * SR)
    start = int(offset_s * SR) % x.size
    idx = (start + np.arange(n)) % x.size
    pcm = x[idx].tobytes()
    step = SR * chunk_ms // 1000 * 2
    return [pcm[i : i + step] for i in range(0, len(pcm), step)]


def frames_per_chunk(chunks: Sequence[bytes], engine: str = "real") -> tuple[list[int], int]:
    """How many frames the server's engine decides on each push, and on the final flush."""
    from bench.null_engine import NullSession
    from lipstream.core.protocol import Start, default_session_factory

    start = Start(sample_rate=SR)
    s = NullSession(start) if engine == "null" else default_session_factory(start)
    counts = [len(s.push(c)) for c in chunks]
    return counts, len(s.flush())


def generator_count(n: int, asked: int) -> int:
    """Load-generator processes for N clients: ``asked``, or with 0 one per
    :data:`CLIENTS_PER_GENERATOR` clients and at least 2 (never more than N)."""
    g = asked if asked > 0 else max(2, math.ceil(n / CLIENTS_PER_GENERATOR))
    return max(1, min(g, n))


def phases(n: int, chunk_ms: int, seed: int) -> list[float]:
    """Each client's random arrival phase (s), uniform in one chunk interval."""
    rng = np.random.default_rng(seed)
    return [float(x) for x in rng.uniform(0.0, chunk_ms / 1000.0, n)]


def latency_cdf(lat_ms: Sequence[float]) -> dict[str, float]:
    """{"<=B": share of latencies at or under B ms} for B in LAT_BUCKETS_MS."""
    if not lat_ms:
        return {}
    x = np.sort(np.asarray(lat_ms))
    return {f"<={b}": float(np.searchsorted(x, b, side="right")) / x.size for b in LAT_BUCKETS_MS}


# --- load generator (a child process) ---------------------------------------------------


def message_map(counts: Sequence[int], flush: int, mouths: bool) -> tuple[list[int], list[int]]:
    """For the n-th binary message a client receives: (the chunk it completes, or -1 if
    none does; the frames it carries). One per frame (the last frame of a chunk completes
    it), or with ``mouths`` one per chunk that decides frames, then the flush."""
    chunk_of: list[int] = []
    frames: list[int] = []
    for k, c in enumerate(counts):
        if mouths and c:
            chunk_of.append(k)
            frames.append(c)
        elif c:
            chunk_of += [-1] * (c - 1) + [k]
            frames += [1] * c
    if flush:
        chunk_of += [-1] if mouths else [-1] * flush
        frames += [flush] if mouths else [1] * flush
    return chunk_of, frames


async def _client(
    ws: Any,
    i: int,
    spec: dict[str, Any],
    chunks: list[bytes],
    counts: list[int],
    flush: int,
    t0: float,
) -> dict[str, Any]:
    """Client ``i`` of N on an open, started connection: stream, ``end``, wait for ``ended``."""
    dt = spec["chunk_ms"] / 1000.0
    start = t0 + spec["phases"][i]
    w0, w1 = t0 + spec["warmup"], t0 + spec["seconds"] - 0.5
    chunk_of, carried = message_map(counts, flush, spec.get("mouths", False))
    sent_at = [0.0] * len(chunks)
    lat: list[float] = []
    lag: list[float] = []
    out: dict[str, Any] = {"lat": lat, "lag": lag, "frames": 0, "ended": False, "error": None}

    async def receiver() -> None:
        n = 0
        async for msg in ws:
            if isinstance(msg, bytes):  # msgpack mouth (or mouths); order is guaranteed
                now = time.monotonic()
                k = chunk_of[n] if n < len(chunk_of) else -1
                if k >= 0 and sent_at[k] and w0 <= sent_at[k] <= w1:
                    lat.append(round((now - sent_at[k]) * 1000.0, 3))
                out["frames"] += carried[n] if n < len(carried) else 1
                n += 1
            else:
                m = json.loads(msg)
                if m.get("type") == "ended":
                    out["ended"] = True
                elif m.get("type") == "error":
                    out["error"] = f"{m.get('code')}: {m.get('message')}"

    rx = asyncio.ensure_future(receiver())
    try:
        for k, chunk in enumerate(chunks):
            due = start + k * dt
            now = time.monotonic()
            if due > now:
                await asyncio.sleep(due - now)
            now = time.monotonic()
            sent_at[k] = now
            if w0 <= now <= w1:
                lag.append(round((now - due) * 1000.0, 3))
            await ws.send(chunk)
        await ws.send(json.dumps({"type": "end"}))
        await asyncio.wait_for(rx, spec["end_timeout"])
    except Exception as e:  # reported per client, never silently
        out["error"] = out["error"] or f"{type(e).__name__}: {e}"
    finally:
        rx.cancel()
        with contextlib.suppress(Exception):
            await ws.close()
    return out


async def _own_lag(w0: float, w1: float, period: float = 0.005) -> list[float]:
    """How late (ms) this generator's loop woke a ``period`` timer within [w0, w1]."""
    late: list[float] = []
    while (t := time.monotonic()) < w1:
        await asyncio.sleep(period)
        if t >= w0:
            late.append((time.monotonic() - t - period) * 1000.0)
    return late


async def _generator(spec: dict[str, Any]) -> dict[str, Any]:
    from websockets.asyncio.client import connect

    chunks = stream_chunks(spec["seconds"], spec["chunk_ms"], spec["offset_s"])
    counts, flush = frames_per_chunk(chunks, spec.get("engine", "real"))
    start = {"type": "start", "v": 1, "sample_rate": SR}
    start_msg = json.dumps({**start, "mouths": True} if spec.get("mouths") else start)
    sem = asyncio.Semaphore(32)
    errors: list[str] = []

    async def open_one() -> Any:
        async with sem:
            ws = await connect(spec["url"], compression=None, open_timeout=20, max_size=1 << 20)
            await ws.send(start_msg)
            reply = json.loads(await asyncio.wait_for(ws.recv(), 20))
            if reply.get("type") != "started":
                raise RuntimeError(f"start refused: {reply}")
            return ws

    opened = await asyncio.gather(*(open_one() for _ in spec["clients"]), return_exceptions=True)
    conns = [c for c in opened if not isinstance(c, BaseException)]
    errors += [f"connect: {type(c).__name__}: {c}" for c in opened if isinstance(c, BaseException)]
    print("READY", flush=True)
    line = await asyncio.get_running_loop().run_in_executor(None, sys.stdin.readline)
    t0 = float(line.split()[1])
    ids = list(spec["clients"])[: len(conns)]
    own = asyncio.ensure_future(_own_lag(t0 + spec["warmup"], t0 + spec["seconds"] - 0.5))
    res = await asyncio.gather(
        *(_client(ws, i, spec, chunks, counts, flush, t0) for ws, i in zip(conns, ids, strict=True))
    )
    own_lag = await own
    expected = sum(counts) + flush
    lat = [x for r in res for x in r["lat"]]
    lag = [x for r in res for x in r["lag"]]
    errors += [r["error"] for r in res if r["error"]]
    errors += ["no ended" for r in res if not r["ended"] and not r["error"]]
    return {
        "clients": len(spec["clients"]),
        "frames": sum(r["frames"] for r in res),
        "expected": expected * len(spec["clients"]),
        "lat_ms": lat,
        "lag_ms": lag,
        "errors": errors,
        "own_lag_p99_ms": q(own_lag, 99),
        "own_lag_max_ms": max(own_lag, default=float("nan")),
    }


def generator_main() -> int:
    spec = json.loads(sys.stdin.readline())
    if spec.get("cpus"):
        os.sched_setaffinity(0, set(spec["cpus"]))
    if spec.get("nice"):
        os.nice(spec["nice"])
    from lipstream.server.process import loop_factory

    # The server's own choice (uvloop when installed): a cheaper loop for the generator.
    factory = loop_factory("auto")
    with asyncio.Runner(loop_factory=factory) as runner:
        res = runner.run(_generator(spec))
    res["loop"] = "asyncio" if factory is None else "uvloop"
    # The result goes through a file: a line of it longer than the pipe buffer (64 KiB,
    # from about 100 clients up) came through the pipe cut short.
    fd, path = tempfile.mkstemp(prefix="lipstream-load-", suffix=".json")
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        json.dump(res, fh)
    print("RESULT @" + path, flush=True)
    return 0


def probe_main() -> int:
    """Sleep 5 ms in a loop on the server's CPUs; print how late the wake-ups were (ms).

    A trivial process with the server's CPU set and priority: its lateness is what the
    machine (other jobs, the hypervisor) took from that core, whatever the server does.
    """
    cpus, nice, seconds = json.loads(sys.stdin.readline())
    os.sched_setaffinity(0, set(cpus))
    if nice:
        os.nice(nice)
    late: list[float] = []
    end = time.monotonic() + seconds
    while (t := time.monotonic()) < end:
        time.sleep(0.005)
        late.append((time.monotonic() - t - 0.005) * 1000.0)
    print("RESULT " + json.dumps({"p99": q(late, 99), "max": max(late, default=0.0)}), flush=True)
    return 0


# --- the server and its metrics ---------------------------------------------------------


def scrape(base: str) -> dict[str, float]:
    """``/metrics`` → {'name{labels}': value}."""
    with urllib.request.urlopen(base + "/metrics", timeout=10) as r:
        text = r.read().decode()
    out: dict[str, float] = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            key, _, val = line.rpartition(" ")
            out[key] = float(val)
    return out


def metric(m: dict[str, float], prefix: str) -> float:
    """Sum of every sample whose key starts with ``prefix`` (all label values)."""
    return sum(v for k, v in m.items() if k.startswith(prefix))


def buckets(m: dict[str, float], name: str = HIST) -> list[tuple[float, float]]:
    out = []
    for k, v in m.items():
        if k.startswith(name + "_bucket{"):
            le = k.split('le="', 1)[1].split('"', 1)[0]
            out.append((float(le), v))
    return sorted(out)


def hist_quantile(b0: list[tuple[float, float]], b1: list[tuple[float, float]], q: float) -> float:
    """Quantile of the observations between two scrapes (cumulative buckets), in seconds.

    Linear inside the bucket, as Prometheus's histogram_quantile; +Inf → the last bound.
    """
    d = [(le, c1 - c0) for (le, c1), (_, c0) in zip(b1, b0, strict=True)]
    total = d[-1][1]
    if total <= 0:
        return float("nan")
    rank = q * total
    lo, below = 0.0, 0.0
    for le, cum in d:
        if cum >= rank:
            if le == float("inf"):
                return lo
            return lo + (le - lo) * (rank - below) / max(cum - below, 1e-12)
        lo, below = le, cum
    return lo


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def _pin(cpus: Sequence[int], nice: int) -> None:
    """In a child before exec: CPU set and nice increment."""
    os.sched_setaffinity(0, set(cpus))
    if nice:
        os.nice(nice)


def runq_wait_s(pid: int) -> float:
    """Time all threads of ``pid`` spent runnable but waiting for a CPU (schedstat field 2)."""
    total = 0
    for t in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):
            total += int((t / "schedstat").read_text().split()[1])
    return total / 1e9


def _kill(p: subprocess.Popen[Any]) -> None:
    if p.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    with contextlib.suppress(Exception):
        p.wait(5)


def cores() -> tuple[list[int], list[int]]:
    """(server CPUs, generator CPUs): the first allowed CPU, and the rest (or the same)."""
    cpus = sorted(os.sched_getaffinity(0))
    return cpus[:1], (cpus[1:] or cpus[:1])


async def _warm(url: str) -> None:
    from websockets.asyncio.client import connect

    async with connect(url, compression=None) as ws:
        await ws.send(json.dumps({"type": "start", "v": 1, "sample_rate": SR}))
        await ws.recv()
        for c in stream_chunks(1.0, 100, 0.0):
            await ws.send(c)
        await ws.send(json.dumps({"type": "end"}))
        async for _ in ws:
            pass


def q(xs: Sequence[float], p: float) -> float:
    if not xs:
        return float("nan")
    return float(np.percentile(np.asarray(xs), p))


def _pythonpath(env: dict[str, str]) -> dict[str, str]:
    """``env`` with this checkout first on PYTHONPATH: ``bench`` importable, and the
    server under test this checkout's ``lipstream`` even if another one is installed."""
    parts = [str(REPO_ROOT), str(REPO_ROOT / "service"), env.get("PYTHONPATH", "")]
    return {**env, "PYTHONPATH": os.pathsep.join(p for p in parts if p)}


def helper_env() -> dict[str, str]:
    """Environment of the generators and the probe: this process's, unchanged (so that
    e.g. ``LIPSTREAM_NATURAL_DATA`` reaches ``training.corpus`` in a generator)."""
    return _pythonpath(dict(os.environ))


def server_environ(n: int, extra: dict[str, str] | None = None) -> dict[str, str]:
    """Environment of the server: no ``LIPSTREAM_*`` from this process (the server reads
    them all as its configuration, refuses unknown ones, and the benchmark measures the
    defaults), then the session limits for N clients and ``extra`` (``--server-env``)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("LIPSTREAM_")}
    env["LIPSTREAM_LIMITS_MAX_SESSIONS"] = str(max(256, n + 16))
    env["LIPSTREAM_LIMITS_MAX_SESSIONS_PER_CLIENT"] = str(max(32, n + 16))
    env.update(extra or {})
    return _pythonpath(env)


def server_cmd(engine: str, port: int) -> list[str]:
    if engine == "null":
        return [sys.executable, "-m", "bench.load", "--_server", str(port)]
    return [*lipstream_cmd(), "serve", "--host", "127.0.0.1", "--port", str(port), *QUIET]


def spawn_helper(mode: str, payload: Any, env: dict[str, str]) -> subprocess.Popen[str]:
    """Start ``python -m bench.load <mode>`` (a generator or the probe) and send it its
    JSON job on stdin; the caller reads its stdout and kills it at the end."""
    p = subprocess.Popen(
        [sys.executable, "-m", "bench.load", mode],
        cwd=REPO_ROOT,
        env=env,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    assert p.stdin is not None
    p.stdin.write(json.dumps(payload) + "\n")
    p.stdin.flush()
    return p


def _result(text: str) -> Any:
    """A generator's result: inline JSON, or ``@path`` of a file it wrote (then removed)."""
    if not text.startswith("@"):
        return json.loads(text)
    path = Path(text[1:])
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    finally:
        path.unlink(missing_ok=True)


def run_step(
    n: int,
    chunk_ms: int,
    seconds: float,
    warmup: float,
    generators: int = 0,
    nice: int = 0,
    cpus: tuple[list[int], list[int]] | None = None,
    server_env: dict[str, str] | None = None,
    *,
    engine: str = "real",
    seed: int = 0,
    mouths: bool = False,
) -> dict[str, Any]:
    """One load step; ``cpus`` = (server CPUs, generator CPUs), default :func:`cores`;
    ``generators`` 0: :func:`generator_count`; ``seed`` draws the arrival phases;
    ``mouths``: the clients ask for one ``mouths`` message per chunk (PROTOCOL.md)."""
    if engine not in ENGINES:
        raise ValueError(f"engine={engine!r} not in {ENGINES}")
    srv_cpus, gen_cpus = cpus or cores()
    port = free_port()
    base, url = f"http://127.0.0.1:{port}", f"ws://127.0.0.1:{port}/v1/publish"
    env = server_environ(n, server_env)
    henv = helper_env()
    procs: list[subprocess.Popen[Any]] = []
    log = tempfile.TemporaryFile()  # noqa: SIM115 - the server stderr, closed in finally
    try:
        srv = subprocess.Popen(
            server_cmd(engine, port),
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=log,
            start_new_session=True,
            preexec_fn=functools.partial(_pin, srv_cpus, nice),
        )
        procs.append(srv)
        deadline = time.monotonic() + 30
        while True:
            try:
                with urllib.request.urlopen(base + "/healthz", timeout=1) as r:
                    if r.status == 200:
                        break
            except OSError:
                if time.monotonic() > deadline or srv.poll() is not None:
                    log.seek(0)
                    tail = log.read()[-2000:].decode(errors="replace")
                    raise RuntimeError(f"lipstream serve did not come up:\n{tail}") from None
                time.sleep(0.1)
        asyncio.run(_warm(url))
        rss0 = rss_kib(srv.pid)
        allowed = [
            line.split(":", 1)[1].strip()
            for line in Path(f"/proc/{srv.pid}/status").read_text().splitlines()
            if line.startswith("Cpus_allowed_list:")
        ]

        g = generator_count(n, generators)
        phase = phases(n, chunk_ms, seed)
        for j in range(g):
            spec = {
                "url": url,
                "clients": list(range(j, n, g)),
                "phases": phase,
                "engine": engine,
                "mouths": mouths,
                "chunk_ms": chunk_ms,
                "seconds": seconds,
                "warmup": warmup,
                "offset_s": 5.3 * j,
                "end_timeout": 30.0,
                "cpus": gen_cpus,
                "nice": nice,
            }
            procs.append(spawn_helper("--_generator", spec, henv))
        gens = procs[1:]
        for p in gens:
            assert p.stdout is not None
            line = p.stdout.readline()  # bounded: connect timeouts are 20 s
            if not line.startswith("READY"):
                raise RuntimeError(f"generator {p.pid} failed before READY: {line!r}")
        t0 = time.monotonic() + 0.5
        for p in gens:
            assert p.stdin is not None
            p.stdin.write(f"GO {t0!r}\n")
            p.stdin.flush()
        load0 = os.getloadavg()[0]

        def sleep_until(t: float) -> None:
            time.sleep(max(0.0, t - time.monotonic()))

        sleep_until(t0 + warmup)
        probe = spawn_helper("--_probe", [srv_cpus, nice, seconds - warmup - 1.0], henv)
        procs.append(probe)
        m0, c0, w0 = scrape(base), proc_cpu(srv.pid), time.monotonic()
        r0 = runq_wait_s(srv.pid)
        g0 = [proc_cpu(p.pid) for p in gens]
        peak = rss_kib(srv.pid)
        while time.monotonic() < t0 + seconds - 0.5:
            time.sleep(0.25)
            peak = max(peak, rss_kib(srv.pid))
        m1, c1, w1 = scrape(base), proc_cpu(srv.pid), time.monotonic()
        r1 = runq_wait_s(srv.pid)
        g1 = [proc_cpu(p.pid) for p in gens]

        pout, _ = probe.communicate(timeout=30)
        probed = json.loads(pout.split("RESULT ", 1)[1]) if "RESULT " in pout else {}
        results = []
        for p in gens:
            out, _ = p.communicate(timeout=seconds + 60)
            lines = [x for x in out.splitlines() if x.startswith("RESULT ")]
            if not lines:
                raise RuntimeError(f"generator {p.pid} exited {p.returncode} without a result")
            results.append(_result(lines[-1][len("RESULT ") :]))
        m2 = scrape(base)
    finally:
        for p in reversed(procs):
            _kill(p)
        log.close()

    audio = metric(m1, 'lipstream_audio_seconds_total{source="live"}') - metric(
        m0, 'lipstream_audio_seconds_total{source="live"}'
    )
    lat = [x for r in results for x in r["lat_ms"]]
    lag = [x for r in results for x in r["lag_ms"]]
    errors = [e for r in results for e in r["errors"]]
    frames = sum(r["frames"] for r in results)
    expected = sum(r["expected"] for r in results)
    b0, b1 = buckets(m0), buckets(m1)
    steps = metric(m1, STEPS + "_count") - metric(m0, STEPS + "_count")
    stepped = metric(m1, STEPS + "_sum") - metric(m0, STEPS + "_sum")
    lag0, lag1 = buckets(m0, LAG), buckets(m1, LAG)
    wall = w1 - w0
    gen_core = [(b - a) / wall for a, b in zip(g0, g1, strict=True)]
    gen_lag = [r.get("own_lag_p99_ms", float("nan")) for r in results]
    row: dict[str, Any] = {
        "engine": engine,
        "mouths": mouths,
        "clients": n,
        "chunk_ms": chunk_ms,
        "seed": seed,
        "generators": len(gens),
        "generator_loop": sorted({r.get("loop", "asyncio") for r in results}),
        "seconds": seconds,
        "window_s": w1 - w0,
        "server_core_use": (c1 - c0) / (w1 - w0),
        "cpu_ms_per_audio_s": 1000.0 * (c1 - c0) / audio if audio > 0 else float("nan"),
        "server_runq_wait": (r1 - r0) / (w1 - w0),
        "probe_late_p99_ms": probed.get("p99", float("nan")),
        "probe_late_max_ms": probed.get("max", float("nan")),
        "client_over_20ms": sum(x > LIMIT_MS for x in lat) / len(lat) if lat else float("nan"),
        "generator_core_use": sum(gen_core),
        "generator_core_use_max": max(gen_core),
        "generator_lag_p99_ms": max(gen_lag),
        "generator_lag_max_ms": max(r.get("own_lag_max_ms", float("nan")) for r in results),
        "server_p50_ms": 1000.0 * hist_quantile(b0, b1, 0.50),
        "server_p99_ms": 1000.0 * hist_quantile(b0, b1, 0.99),
        "messages_per_step": stepped / steps if steps > 0 else float("nan"),
        "loop_lag_p99_ms": 1000.0 * hist_quantile(lag0, lag1, 0.99) if lag1 else float("nan"),
        "server_env": dict(server_env or {}),
        "chunks_in_window": b1[-1][1] - b0[-1][1] if b1 else 0,
        "client_p50_ms": q(lat, 50),
        "client_p99_ms": q(lat, 99),
        "client_max_ms": max(lat) if lat else float("nan"),
        "client_latency_cdf": latency_cdf(lat),
        "latency_samples": len(lat),
        "send_lag_p99_ms": q(lag, 99),
        "dropped": metric(m2, "lipstream_dropped_frames_total"),
        "protocol_errors": metric(m2, "lipstream_protocol_errors_total"),
        "frames_received": frames,
        "frames_expected": expected,
        "missing": expected - frames,
        "errors": len(errors),
        "error_examples": sorted(set(errors))[:5],
        "rss_mib_idle": rss0 / 1024.0,
        "rss_kib_per_session": (peak - rss0) / n,
        "server_cpus": srv_cpus,
        "server_cpus_allowed": allowed[0] if allowed else "?",
        "generator_cpus": gen_cpus,
        "load_avg_1m_at_start": load0,
        "load_avg_1m_at_end": os.getloadavg()[0],
    }
    # NaN (no sample) compares false: such a generator is not known to have kept up.
    row["valid"] = bool(
        all(x <= GEN_LAG_LIMIT_MS for x in gen_lag) and max(gen_core) <= GEN_CORE_LIMIT
    )
    row["pass"] = bool(
        row["valid"]
        and row["client_p99_ms"] <= LIMIT_MS
        and row["server_p99_ms"] <= LIMIT_MS
        and row["send_lag_p99_ms"] <= LIMIT_MS
        and row["dropped"] == 0
        and row["missing"] == 0
        and row["errors"] == 0
    )
    return row


# --- report -----------------------------------------------------------------------------


def _verdict(r: dict[str, Any]) -> str:
    if not r.get("valid", True):
        return "invalid (generator lagged)"
    return "yes" if r["pass"] else "**no**"


def markdown(rows: Sequence[dict[str, Any]]) -> str:
    head = (
        "| engine | chunk | N | server core use | CPU ms / audio s / session "
        "| server p50 / p99 ms (histogram) | event loop lag p99 ms | messages / analysis step "
        "| client p50 / p99 / max ms (send → frames) | client ≤ 15 / 20 / 25 ms "
        "| send lag p99 ms | dropped / missing / errors | RSS KiB / session "
        "| generators: n, own lag p99 ms, max core use "
        "| server waiting for CPU | probe late p99 / max ms | load 1m | pass |"
    )
    out = [head, "|" + " --- |" * 18]
    for r in rows:
        cdf = r.get("client_latency_cdf") or {}
        shares = " / ".join(f"{100 * cdf.get(f'<={b}', float('nan')):.1f}" for b in (15, 20, 25))
        engine = r.get("engine", "real") + (" (mouths)" if r.get("mouths") else "")
        out.append(
            f"| {engine} "
            f"| {r['chunk_ms']} ms | {r['clients']} | {100 * r['server_core_use']:.0f} % "
            f"| {r['cpu_ms_per_audio_s']:.2f} "
            f"| {r['server_p50_ms']:.2f} / {r['server_p99_ms']:.2f} "
            f"| {r.get('loop_lag_p99_ms', float('nan')):.1f} "
            f"| {r.get('messages_per_step', float('nan')):.1f} "
            f"| {r['client_p50_ms']:.2f} / {r['client_p99_ms']:.2f} / {r['client_max_ms']:.1f} "
            f"| {shares} % "
            f"| {r['send_lag_p99_ms']:.2f} "
            f"| {r['dropped']:.0f} / {r['missing']} / {r['errors']} "
            f"| {r['rss_kib_per_session']:.0f} "
            f"| {r.get('generators', '?')}, {r.get('generator_lag_p99_ms', float('nan')):.1f}, "
            f"{100 * r.get('generator_core_use_max', float('nan')):.0f} % "
            f"| {100 * r.get('server_runq_wait', float('nan')):.0f} % "
            f"| {r.get('probe_late_p99_ms', float('nan')):.1f} / "
            f"{r.get('probe_late_max_ms', float('nan')):.0f} "
            f"| {r['load_avg_1m_at_start']:.2f} "
            f"| {_verdict(r)} |"
        )
    return "\n".join(out)


def boundary(ramp: Sequence[dict[str, Any]]) -> tuple[int, bool]:
    """(largest N that passed before the ramp's first failure, whether that is only a
    lower bound because the ramp ended on an invalid step or never failed)."""
    best = 0
    for r in ramp:
        if not r.get("valid", True):
            return best, True
        if not r["pass"]:
            return best, False
        best = r["clients"]
    return best, True


def summarize(ramps: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (chunk, engine): every ramp's boundary and their median."""
    groups: dict[tuple[int, str], list[dict[str, Any]]] = {}
    for rp in ramps:
        groups.setdefault((rp["chunk_ms"], rp["engine"]), []).append(rp)
    out = []
    for (chunk, engine), rps in groups.items():
        bounds = [rp["boundary"] for rp in rps]
        out.append(
            {
                "chunk_ms": chunk,
                "engine": engine,
                "boundaries": bounds,
                "lower_bound": [rp["lower_bound"] for rp in rps],
                "median_boundary": float(np.median(bounds)),
            }
        )
    return out


def split_cost(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (chunk, N) run with both engines: median server CPU (ms per session-second)
    and client p99 of each, over the repeats and valid steps; DSP = real − null."""
    by: dict[tuple[int, int, str], list[dict[str, Any]]] = {}
    for r in rows:
        if r.get("valid", True):
            by.setdefault((r["chunk_ms"], r["clients"], r.get("engine", "real")), []).append(r)
    out = []
    for chunk, n in sorted({(c, n) for c, n, _ in by}):
        real, null = by.get((chunk, n, "real")), by.get((chunk, n, "null"))
        if not real or not null:
            continue

        def med(rs: list[dict[str, Any]], k: str) -> float:
            return float(np.median([r[k] for r in rs]))

        cr, cn = med(real, "cpu_ms_per_audio_s"), med(null, "cpu_ms_per_audio_s")
        out.append(
            {
                "chunk_ms": chunk,
                "clients": n,
                "cpu_real": cr,
                "cpu_transport": cn,
                "cpu_dsp": cr - cn,
                "p99_real": med(real, "client_p99_ms"),
                "p99_transport": med(null, "client_p99_ms"),
            }
        )
    return out


def summary_markdown(summary: Sequence[dict[str, Any]], split: Sequence[dict[str, Any]]) -> str:
    out = [
        "| engine | chunk | boundary of each ramp (N) | median boundary |",
        "| --- | --- | --- | --- |",
    ]
    for s in summary:
        each = ", ".join(
            f"≥ {b}" if lb else str(b)
            for b, lb in zip(s["boundaries"], s["lower_bound"], strict=True)
        )
        out.append(f"| {s['engine']} | {s['chunk_ms']} ms | {each} | {s['median_boundary']:.0f} |")
    if split:
        out += [
            "",
            "| chunk | N | server CPU ms / session-s: real engine | null engine (transport) "
            "| difference (DSP) | client p99 ms: real / null |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for c in split:
            out.append(
                f"| {c['chunk_ms']} ms | {c['clients']} | {c['cpu_real']:.2f} "
                f"| {c['cpu_transport']:.2f} | {c['cpu_dsp']:.2f} "
                f"| {c['p99_real']:.2f} / {c['p99_transport']:.2f} |"
            )
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--_generator"]:
        return generator_main()
    if argv[:1] == ["--_probe"]:
        return probe_main()
    if argv[:1] == ["--_server"]:
        from bench.null_engine import serve

        return serve(int(argv[1]))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--clients", type=int, nargs="+", default=list(RAMP))
    ap.add_argument("--chunk-ms", type=int, nargs="+", default=[100, 20], choices=[20, 100])
    ap.add_argument("--engine", nargs="+", default=list(ENGINES), choices=ENGINES)
    ap.add_argument("--repeats", type=int, default=3, help="ramps per chunk size and engine")
    ap.add_argument(
        "--mouths",
        action="store_true",
        help="clients ask for one 'mouths' message per chunk instead of one 'mouth' per frame",
    )
    ap.add_argument("--seconds", type=float, default=25.0, help="audio per client per step")
    ap.add_argument("--warmup", type=float, default=4.0, help="seconds before the window")
    ap.add_argument(
        "--generators",
        type=int,
        default=0,
        help=f"load-generator processes (0: one per {CLIENTS_PER_GENERATOR} clients, >= 2)",
    )
    ap.add_argument(
        "--nice",
        type=int,
        default=0,
        help="nice increment of server and generators (< 0 needs root): on a shared machine, "
        "-10 keeps other jobs from preempting the measured processes",
    )
    ap.add_argument("--no-stop", action="store_true", help="run every N even after a failure")
    ap.add_argument(
        "--server-env",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="environment of the server, e.g. LIPSTREAM_SERVER_BATCH_WINDOW_MS=5 (repeatable)",
    )
    ap.add_argument("--out", type=Path, default=OUT_DIR / "load.json")
    args = ap.parse_args(argv)
    if args.seconds < args.warmup + 1.5:
        ap.error(f"--seconds={args.seconds} must be >= --warmup + 1.5")
    if max(args.clients) > 2000:
        ap.error("--clients above 2000: bounded on purpose")
    if not 1 <= args.repeats <= 9:
        ap.error(f"--repeats={args.repeats} not in 1..9")
    server_env = dict(kv.split("=", 1) for kv in args.server_env)
    if any(not k.startswith("LIPSTREAM_") for k in server_env):
        ap.error(f"--server-env names must start with LIPSTREAM_: {sorted(server_env)}")
    srv_cpus, gen_cpus = cores()
    res: dict[str, Any] = {
        "machine": machine(),
        "server_cpus": srv_cpus,
        "generator_cpus": gen_cpus,
        "command": "python -m bench.load " + " ".join(argv),
        "nice": args.nice,
        "rows": [],
        "ramps": [],
    }
    os.sched_setaffinity(0, set(gen_cpus))  # keep this process off the server's core
    for chunk_ms in args.chunk_ms:
        for repeat in range(args.repeats):
            for engine in args.engine:  # interleaved, so both see the same machine
                ramp: list[dict[str, Any]] = []
                for n in args.clients:
                    row = run_step(
                        n,
                        chunk_ms,
                        args.seconds,
                        args.warmup,
                        args.generators,
                        args.nice,
                        (srv_cpus, gen_cpus),
                        server_env,
                        engine=engine,
                        seed=1_000_003 * repeat + n,
                        mouths=args.mouths,
                    )
                    row["repeat"] = repeat
                    ramp.append(row)
                    res["rows"].append(row)
                    print(markdown([row]).splitlines()[-1], flush=True)
                    if not row["valid"] or (not row["pass"] and not args.no_stop):
                        break
                b, lower = boundary(ramp)
                res["ramps"].append(
                    {
                        "chunk_ms": chunk_ms,
                        "engine": engine,
                        "repeat": repeat,
                        "boundary": b,
                        "lower_bound": lower,
                    }
                )
    res["summary"] = summarize(res["ramps"])
    res["split"] = split_cost(res["rows"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1), encoding="utf-8")
    print()
    print(markdown(res["rows"]))
    print()
    print(summary_markdown(res["summary"], res["split"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
