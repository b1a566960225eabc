"""Cost of one stream: CPU per second of audio, real-time factor, memory per session.

    python -m bench.cost [--repeats 5] [--sessions 200] [--seconds 60] [--no-subprocess]
                         [--out bench/out/cost.json]

Audio: 16 kHz natural corpus recordings (training/corpus.py) concatenated in corpus order
until ≥ ``--seconds`` (default 60 s), written to ``bench/out/cost_long.wav`` (s16le).

1. Streaming CPU: a default :class:`~lipstream.core.session.Session` (16 kHz s16le,
   24 fps, streaming filter, default look-ahead, every output set) fed the PCM bytes in
   chunks of 10, 20 and 100 ms and whole, then flushed.  ``time.process_time`` around
   session creation + all pushes + flush, repeated, median; reported as ms of CPU per
   second of audio (the goal: ≤ 2 ms).  Also key + lip height only (``outputs=[]``),
   and the offline filters (``offline``, ``reference``) fed whole.
2. ``lipstream analyze FILE -o OUT`` as a subprocess: wall (perf_counter) and CPU
   (``RUSAGE_CHILDREN`` user + sys), median of repeats; real-time factor = wall / audio
   seconds.  The same on a 1 s file gives the fixed start-up cost (imports).
3. ``POST /v1/analyze``: ``lipstream serve`` on a free loopback port, the same WAV
   posted, wall time of the request (median of repeats), and the server process's CPU
   for it (``/proc/<pid>/stat`` utime + stime).
4. Memory per session: tracemalloc (numpy reports its buffers to it) snapshot before
   and after creating ``--sessions`` sessions and feeding each 10 s in 100 ms chunks
   (frames discarded, ``gc.collect()`` before each snapshot), size difference / N.
   Module-level caches are warmed by one session before the first snapshot; the set-field
   memo (one bounded cache of the process, shared by all sessions) is emptied before the
   second and its size reported apart.
5. Profile: cProfile of one 100 ms-chunk stream over the long file: per-stage cumulative
   time and the top functions by own time.  Profiler overhead inflates Python-heavy
   stages; shares are indicative.
"""

from __future__ import annotations

import argparse
import cProfile
import functools
import gc
import json
import os
import platform
import pstats
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
import urllib.request
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.io import wavfile

from lipstream.core import sets, warm
from lipstream.core.session import Session, SessionConfig
from training.corpus import REPO_ROOT, load_corpus

SR = 16000
CHUNKS_MS: tuple[int | None, ...] = (10, 20, 100, None)  # None = whole file
OUT_DIR = REPO_ROOT / "bench" / "out"

#: (label, module file suffix, function name) of the pipeline stages, in order
STAGES: tuple[tuple[str, str, str], ...] = (
    ("Session.push (every stage below)", "core/session.py", "push"),
    ("pcm.decode", "core/pcm.py", "decode"),
    ("Framer.push", "core/pcm.py", "push"),
    ("formants.analyse", "core/formants.py", "analyse"),
    ("  kernels.analyse_rows (the whole analysis, compiled)", "core/kernels.py", "analyse_rows"),
    ("LipHeightTracker.push", "core/tracker.py", "push"),
    ("  tracker.track_loop (compiled)", "core/tracker.py", "track_loop"),
    ("EltStage.push", "core/lipheight.py", "push"),
    ("  kernels.elt_push (compiled)", "core/kernels.py", "elt_push"),
    ("LimitedFilter.push_many", "core/streaming.py", "push_many"),
    ("  kernels.level_keys (compiled)", "core/kernels.py", "level_keys"),
    ("VisemeStage.observe", "core/visemes.py", "observe"),
    ("Session._frames (labels and fields)", "core/session.py", "_frames"),
    ("  VisemeStage.label_many", "core/visemes.py", "label_many"),
    (
        "    VisemeStage._advance (cues, compiled: kernels.viseme_cues_z)",
        "core/visemes.py",
        "_advance",
    ),
    ("  sets.frame_fields", "core/sets.py", "frame_fields"),
    ("  sets.frame_fields_many", "core/sets.py", "frame_fields_many"),
)


def machine() -> dict[str, Any]:
    cpu = "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "nproc": os.cpu_count(),
        "cpu": cpu,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"),
        "code": code_state(),
    }


def code_state() -> str:
    """HEAD and any uncommitted changes under service/ (others may be editing the core)."""
    try:
        git = ["git", "-C", str(REPO_ROOT)]
        head = subprocess.run(
            [*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        )
        dirty = subprocess.run(
            [*git, "diff", "--name-only", "HEAD", "--", "service"], capture_output=True, text=True
        )
    except OSError:
        return "?"
    files = dirty.stdout.split()
    return head.stdout.strip() + (f" + uncommitted {', '.join(files)}" if files else "")


def long_audio(seconds: float) -> npt.NDArray[np.int16]:
    """16 kHz natural recordings concatenated until ≥ ``seconds``, as int16."""
    parts: list[npt.NDArray[np.float64]] = []
    total = 0
    for u in load_corpus("natural"):
        x, sr = u.read()
        if sr != SR:
            continue
        parts.append(x)
        total += x.size
        if total >= seconds * SR:
            break
    x = np.concatenate(parts)
    return np.asarray(np.clip(np.round(x * 32768.0), -32768, 32767).astype(np.int16))


def chunks(pcm: bytes, chunk_ms: int | None) -> list[bytes]:
    if chunk_ms is None:
        return [pcm]
    step = SR * chunk_ms // 1000 * 2
    return [pcm[i : i + step] for i in range(0, len(pcm), step)]


def stream_once(parts: Sequence[bytes], cfg: SessionConfig) -> int:
    # One stream from cold: without this, repeats of the same audio would find its set
    # fields remembered by the run before (sets.frame_fields' memo).
    sets.clear_memo()
    s = Session(cfg)
    n = 0
    for p in parts:
        n += len(s.push(p))
    return n + len(s.flush())


def cpu_median(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.process_time()
        fn()
        times.append(time.process_time() - t)
    return statistics.median(times)


def streaming_cpu(pcm: bytes, seconds: float, repeats: int) -> list[dict[str, Any]]:
    rows = []
    configs: list[tuple[str, SessionConfig, tuple[int | None, ...]]] = [
        ("streaming, all outputs", SessionConfig(sample_rate=SR), CHUNKS_MS),
        (
            "streaming, key + lip only",
            SessionConfig(sample_rate=SR, outputs=frozenset()),
            CHUNKS_MS,
        ),
        ("offline", SessionConfig(sample_rate=SR, filter="offline"), (None,)),
        ("reference", SessionConfig(sample_rate=SR, filter="reference"), (None,)),
    ]
    for label, cfg, sizes in configs:
        for ms in sizes:
            parts = chunks(pcm, ms)
            stream_once(parts, cfg)  # warm-up (caches, model load)
            cpu = cpu_median(functools.partial(stream_once, parts, cfg), repeats)
            rows.append(
                {
                    "mode": label,
                    "chunk_ms": ms,
                    "cpu_s": cpu,
                    "ms_per_audio_s": 1000.0 * cpu / seconds,
                }
            )
            print(
                f"{label:28s} chunk {ms!s:>5} ms: {rows[-1]['ms_per_audio_s']:.2f} ms/s",
                file=sys.stderr,
            )
    return rows


def lipstream_cmd() -> list[str]:
    """The installed ``lipstream`` console script next to this interpreter (not a
    pyenv shim, whose bash start-up would be counted), else ``python -m lipstream.cli``."""
    script = Path(sys.executable).parent / "lipstream"
    return [str(script)] if script.exists() else [sys.executable, "-m", "lipstream.cli"]


def cli_rtf(wav: Path, tiny: Path, seconds: float, repeats: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, path, dur in (("long", wav, seconds), ("1 s", tiny, 1.0)):
        walls, cpus = [], []
        for _ in range(repeats):
            with tempfile.NamedTemporaryFile(suffix=".json") as tmp:
                r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
                t = time.perf_counter()
                subprocess.run(
                    [*lipstream_cmd(), "analyze", str(path), "-o", tmp.name],
                    check=True,
                    stdout=subprocess.DEVNULL,
                )
                walls.append(time.perf_counter() - t)
                r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
                cpus.append(r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime)
        w, c = statistics.median(walls), statistics.median(cpus)
        out[name] = {
            "audio_s": dur,
            "wall_s": w,
            "cpu_s": c,
            "rtf_wall": w / dur,
            "rtf_cpu": c / dur,
        }
    return out


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def proc_cpu(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks  # utime, stime


QUIET = ("--log-level", "warning")


def http_rtf(wav: Path, seconds: float, repeats: int) -> dict[str, Any]:
    port = free_port()
    srv = subprocess.Popen(
        [*lipstream_cmd(), "serve", "--host", "127.0.0.1", "--port", str(port), *QUIET],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                with urllib.request.urlopen(base + "/healthz", timeout=1) as r:
                    if r.status == 200:
                        break
            except OSError:
                if time.monotonic() > deadline or srv.poll() is not None:
                    raise RuntimeError("lipstream serve did not come up") from None
                time.sleep(0.2)
        body = wav.read_bytes()

        def post() -> int:
            req = urllib.request.Request(
                base + "/v1/analyze", data=body, headers={"Content-Type": "audio/wav"}
            )
            with urllib.request.urlopen(req, timeout=300) as r:
                return len(r.read())

        post()  # warm-up
        walls, cpus = [], []
        for _ in range(repeats):
            c0 = proc_cpu(srv.pid)
            t = time.perf_counter()
            post()
            walls.append(time.perf_counter() - t)
            cpus.append(proc_cpu(srv.pid) - c0)
    finally:
        srv.terminate()
        try:
            srv.wait(timeout=15)
        except subprocess.TimeoutExpired:
            srv.kill()
            srv.wait()
    w, c = statistics.median(walls), statistics.median(cpus)
    return {
        "audio_s": seconds,
        "wall_s": w,
        "server_cpu_s": c,
        "rtf_wall": w / seconds,
        "rtf_cpu": c / seconds,
    }


def memory_per_session(pcm: bytes, n: int, feed_s: float = 10.0) -> dict[str, Any]:
    parts = chunks(pcm[: int(feed_s * SR) * 2], 100)
    cfg = SessionConfig(sample_rate=SR)
    stream_once(parts, cfg)  # warm caches (plans, mel matrix, viseme model)
    gc.collect()
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    sessions = []
    for _ in range(n):
        s = Session(cfg)
        for p in parts:
            s.push(p)
        sessions.append(s)
    gc.collect()
    with_memo = tracemalloc.take_snapshot()
    # The set-field memo (sets.frame_fields) is one bounded cache of the process, shared by
    # every session: reported on its own, not divided among the sessions.
    sets.clear_memo()
    gc.collect()
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    memo = sum(st.size_diff for st in with_memo.compare_to(after, "lineno"))
    stats = after.compare_to(before, "lineno")
    total = sum(st.size_diff for st in stats)
    top = [
        {
            "where": f"{Path(st.traceback[0].filename).name}:{st.traceback[0].lineno}",
            "kib_per_session": st.size_diff / n / 1024,
        }
        for st in stats[:10]
    ]
    del sessions
    return {
        "sessions": n,
        "fed_s": feed_s,
        "kib_per_session": total / n / 1024,
        "memo_kib": memo / 1024,
        "top": top,
    }


def profile(pcm: bytes, seconds: float, top_n: int = 15) -> dict[str, Any]:
    parts = chunks(pcm, 100)
    cfg = SessionConfig(sample_rate=SR)
    stream_once(parts, cfg)
    prof = cProfile.Profile()
    prof.enable()
    stream_once(parts, cfg)
    prof.disable()
    st = pstats.Stats(prof)
    raw: dict[tuple[str, int, str], tuple[int, int, float, float, Any]] = st.stats  # type: ignore[attr-defined]
    total = sum(v[2] for v in raw.values())
    stages = []
    for label, suffix, fn in STAGES:
        hits = [v for k, v in raw.items() if k[0].endswith(suffix) and k[2] == fn]
        # the two push() in lipheight.py: tell them apart by class via the first line
        if label.startswith(("LipHeightTracker", "EltStage")):
            hits = [
                v
                for k, v in raw.items()
                if k[0].endswith(suffix) and k[2] == fn and _in_class(k, label.split(".")[0])
            ]
        if label.startswith(("Framer", "Session")):
            cls = label.split(".")[0]
            hits = [
                v
                for k, v in raw.items()
                if k[0].endswith(suffix) and k[2] == fn and _in_class(k, cls)
            ]
        ct = sum(v[3] for v in hits)
        calls = sum(v[1] for v in hits)
        stages.append(
            {"stage": label, "calls": calls, "cum_s": ct, "share": ct / total if total else 0}
        )
    rows = sorted(raw.items(), key=lambda kv: kv[1][2], reverse=True)[:top_n]
    top = [
        {
            "function": f"{_short(k[0])}:{k[1]}({k[2]})",
            "calls": v[1],
            "own_s": v[2],
            "cum_s": v[3],
            "own_share": v[2] / total if total else 0,
        }
        for k, v in rows
    ]
    return {"audio_s": seconds, "profiled_total_s": total, "stages": stages, "top": top}


def _short(path: str) -> str:
    p = Path(path)
    if "lipstream" in p.parts:
        return "/".join(p.parts[p.parts.index("lipstream") :])
    if "numpy" in p.parts:
        return "numpy/" + p.name
    return p.name


def _in_class(key: tuple[str, int, str], cls: str) -> bool:
    """Whether the function at ``key`` (file, line, name) is defined inside ``class cls``."""
    try:
        lines = Path(key[0]).read_text().splitlines()[: key[1]]
    except OSError:
        return False
    for line in reversed(lines):
        if line.startswith("class "):
            return line[6:].split("(")[0].split(":")[0].strip() == cls
    return False


def markdown(res: dict[str, Any]) -> str:
    m = res["machine"]
    out = [
        f"Machine: {m['nproc']} cores, {m['cpu']}, Python {m['python']}, numpy {m['numpy']}, "
        f"OPENBLAS_CORETYPE={m['OPENBLAS_CORETYPE'] or '(unset)'}; code {m.get('code', '?')}.  "
        f"Audio: {res['audio_s']:.1f} s "
        "of 16 kHz natural speech (bench/out/cost_long.wav).",
        "",
        f"### CPU per second of audio (process_time, median of {res['repeats']})",
        "",
        "| mode | chunk | ms CPU / s audio | × real time |",
        "|---|---|---|---|",
    ]
    for r in res["streaming"]:
        ch = "whole file" if r["chunk_ms"] is None else f"{r['chunk_ms']} ms"
        out.append(
            f"| {r['mode']} | {ch} | {r['ms_per_audio_s']:.2f} | {1000 / r['ms_per_audio_s']:.0f} |"
        )
    if "cli" in res:
        out += [
            "",
            "### Offline real-time factor",
            "",
            "| path | audio s | wall s | CPU s | RTF (wall) | RTF (CPU) |",
            "|---|---|---|---|---|---|",
        ]
        for name, r in res["cli"].items():
            out.append(
                f"| `lipstream analyze` ({name}) | {r['audio_s']:.1f} | {r['wall_s']:.2f} | "
                f"{r['cpu_s']:.2f} | "
                f"{r['rtf_wall']:.4f} | {r['rtf_cpu']:.4f} |"
            )
    if "http" in res:
        r = res["http"]
        out.append(
            f"| `POST /v1/analyze` (long) | {r['audio_s']:.1f} | {r['wall_s']:.2f} | "
            f"{r['server_cpu_s']:.2f} (server) | "
            f"{r['rtf_wall']:.4f} | {r['rtf_cpu']:.4f} |"
        )
    mem = res["memory"]
    out += [
        "",
        f"### Memory per session (tracemalloc, {mem['sessions']} sessions "
        f"after {mem['fed_s']:.0f} s each)",
        "",
        f"**{mem['kib_per_session']:.1f} KiB per session**, plus the set-field memo "
        f"shared by all ({mem['memo_kib']:.0f} KiB).  Largest allocation sites (KiB per session):",
        "",
        "| where | KiB |",
        "|---|---|",
    ]
    out += [f"| {t['where']} | {t['kib_per_session']:.1f} |" for t in mem["top"]]
    if "memory_60s" in res:
        m60 = res["memory_60s"]
        out += [
            "",
            f"After {m60['fed_s']:.0f} s ({m60['sessions']} sessions): "
            f"{m60['kib_per_session']:.1f} KiB per session, the memo {m60['memo_kib']:.0f} KiB.",
        ]
    pr = res["profile"]
    out += [
        "",
        f"### Profile: one 100 ms-chunk stream, {pr['audio_s']:.0f} s audio, cProfile "
        f"(profiled total {pr['profiled_total_s']:.2f} s)",
        "",
        "| stage | calls | cum s | share % |",
        "|---|---|---|---|",
    ]
    out += [
        f"| {s['stage']} | {s['calls']} | {s['cum_s']:.3f} | {100 * s['share']:.1f} |"
        for s in pr["stages"]
    ]
    out += ["", "| function (own time) | calls | own s | cum s | own % |", "|---|---|---|---|---|"]
    out += [
        f"| `{t['function']}` | {t['calls']} | {t['own_s']:.3f} | {t['cum_s']:.3f} "
        f"| {100 * t['own_share']:.1f} |"
        for t in pr["top"]
    ]
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    warm.warm_up()  # steady state: the kernels compile (or load) once per process
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sessions", type=int, default=200)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--no-subprocess", action="store_true", help="skip lipstream analyze / serve")
    ap.add_argument("--out", type=Path, default=OUT_DIR / "cost.json")
    args = ap.parse_args(argv)

    x = long_audio(args.seconds)
    seconds = x.size / SR
    OUT_DIR.mkdir(parents=True, exist_ok=True)
    wav = OUT_DIR / "cost_long.wav"
    tiny = OUT_DIR / "cost_1s.wav"
    wavfile.write(wav, SR, x)
    wavfile.write(tiny, SR, x[:SR])
    pcm = x.astype("<i2").tobytes()
    res: dict[str, Any] = {"machine": machine(), "audio_s": seconds, "repeats": args.repeats}
    res["streaming"] = streaming_cpu(pcm, seconds, args.repeats)
    if not args.no_subprocess:
        res["cli"] = cli_rtf(wav, tiny, seconds, max(3, args.repeats // 2 + 1))
        res["http"] = http_rtf(wav, seconds, max(3, args.repeats // 2 + 1))
    res["memory"] = memory_per_session(pcm, args.sessions)
    # the same after a minute, fewer sessions: does per-session state grow with time?
    res["memory_60s"] = memory_per_session(
        pcm, max(1, args.sessions // 10), feed_s=min(60.0, seconds)
    )
    res["profile"] = profile(pcm, seconds)
    args.out.write_text(json.dumps(res, indent=1), encoding="utf-8")
    print(markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
