"""Start-up: from ``lipstream serve`` spawned to listening, with empty caches and warm.

    python -m bench.startup [--repeats 3] [--deadline 120]

Each repeat makes a fresh, empty numba cache (``NUMBA_CACHE_DIR`` in a temporary
directory), then starts ``python -m lipstream.cli serve --port 0`` three ways, one after
another, and times each from the spawn to the ``lipstream: listening on`` line on stderr
(what tests, scripts and orchestrators wait for):

* **cold**: the empty cache (the first start of an install: every kernel compiled);
* **warm**: the cache the cold start filled;
* **import**: ``python -c "import lipstream.server.app"`` with the warm cache, the part
  of a warm start that is Python's imports alone.

Before the first start the package's bytecode is compiled (``compileall`` into the
``__pycache__`` folders beside its sources, which git ignores), as ``pip install`` does for
an install: a checkout run with ``PYTHONDONTWRITEBYTECODE=1`` would otherwise compile every
module of the package again at each start (about 0.3 s, more on a busy machine).

Each server is stopped (SIGTERM to its process group, then SIGKILL) before the next
starts; nothing but loopback is used.  The numba cache and the server's stderr are
removed with the temporary directory.  Prints one table: the median, minimum and maximum
of each over the repeats, and the warm-up's own line ("kernels compiled in ...").
"""

from __future__ import annotations

import argparse
import compileall
import contextlib
import importlib.util
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

LISTENING = "lipstream: listening on"


def _env(cache: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["NUMBA_CACHE_DIR"] = str(cache)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def compile_package() -> Path:
    """Compile the bytecode of the ``lipstream`` that the servers will import; its folder."""
    spec = importlib.util.find_spec("lipstream")
    assert spec is not None and spec.submodule_search_locations, "lipstream is not importable"
    where = Path(next(iter(spec.submodule_search_locations)))
    if not compileall.compile_dir(where, quiet=1):
        raise RuntimeError(f"compileall failed in {where}")
    return where


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=10)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)


def time_serve(cache: Path, deadline: float) -> tuple[float, str]:
    """Seconds from spawning ``lipstream serve`` to its listening line, and the warm-up's
    line about the kernels (its last line before listening that mentions them)."""
    cmd = [sys.executable, "-m", "lipstream.cli", "serve", "--host", "127.0.0.1", "--port", "0"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        cmd,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(cache),
        start_new_session=True,
    )
    kernels_line = ""
    try:
        assert proc.stderr is not None
        for line in proc.stderr:  # the deadline is checked per line; a silent hang is
            # bounded by the watchdog below
            if "kernel" in line:
                kernels_line = line.strip()
            if line.startswith(LISTENING):
                return time.perf_counter() - t0, kernels_line
            if time.perf_counter() - t0 > deadline:
                break
        raise RuntimeError(f"lipstream serve did not listen within {deadline} s: {cmd}")
    finally:
        _stop(proc)


def time_import(cache: Path, deadline: float) -> float:
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-c", "import lipstream.server.app"],
        env=_env(cache),
        check=True,
        timeout=deadline,
    )
    return time.perf_counter() - t0


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--deadline", type=float, default=120.0, help="seconds per start")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats must be at least 1, not {args.repeats}")

    def watchdog(*_: object) -> None:
        raise TimeoutError(f"a start took longer than {args.deadline} s")

    signal.signal(signal.SIGALRM, watchdog)
    where = compile_package()
    cold: list[float] = []
    warm: list[float] = []
    imports: list[float] = []
    lines: list[str] = []
    for _ in range(args.repeats):
        with tempfile.TemporaryDirectory(prefix="lipstream-startup-") as tmp:
            cache = Path(tmp) / "numba-cache"
            cache.mkdir()
            for out in (cold, warm):
                signal.alarm(int(args.deadline) + 5)
                t, line = time_serve(cache, args.deadline)
                signal.alarm(0)
                out.append(t)
                lines.append(line)
            imports.append(time_import(cache, args.deadline))
        print(
            f"[cold {cold[-1]:.2f} s, warm {warm[-1]:.2f} s, imports {imports[-1]:.2f} s]",
            file=sys.stderr,
            flush=True,
        )
    print(
        f"{args.repeats} repeats, {os.cpu_count()} cores, load average "
        f"{os.getloadavg()[0]:.1f}; lipstream from {where} (bytecode compiled)"
    )
    print("| start | median s | min s | max s |")
    print("|---|---|---|---|")
    for name, xs in (("cold (empty cache)", cold), ("warm (cache filled)", warm),
                     ("imports alone (warm)", imports)):  # fmt: skip
        print(f"| {name} | {statistics.median(xs):.2f} | {min(xs):.2f} | {max(xs):.2f} |")
    print("\nwarm-up lines (cold, warm):")
    for line in lines[:2]:
        print(f"    {line}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
