"""The first start says what it does while the kernels compile, compiles them in parallel
processes where cores are free, and later starts load them from the cache."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from harness import deadline, run

#: prepare() with free cores (forced: the test machine's load must not decide the path),
#: then where each kernel came from in this process: (cache hits, compiles).
PROBE = """
import json, sys
from lipstream.core import kernels, warm
from lipstream.server import warmup
if sys.argv[1] == "parallel":
    warmup._free_cores = lambda: 99.0
warmup.prepare(sys.stdout)
print(json.dumps({n: [sum(d.stats.cache_hits.values()), sum(d.stats.cache_misses.values())]
                  for n, (d, _) in warm.WARM_UP_STEPS.items()}))
"""


def probe(cache: Path, mode: str) -> tuple[list[str], dict[str, list[int]]]:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    r = run(
        [sys.executable, "-c", PROBE, mode],
        env=env,
        capture_output=True,
        text=True,
        timeout=deadline(240),
    )
    assert r.returncode == 0, r.stderr[-3000:]
    *lines, last = r.stdout.splitlines()
    return lines, json.loads(last)


def test_cold_start_compiles_in_parallel_then_every_start_loads_from_the_cache(
    tmp_path: Path,
) -> None:
    lines, origin = probe(tmp_path, "parallel")
    assert lines[0].startswith("lipstream: compiling the engine kernels in 2 processes"), lines
    assert str(tmp_path) in lines[0]
    assert lines[-1].startswith("lipstream: engine kernels ready in "), lines
    # The children compiled every kernel into the cache; this process only loaded them.
    assert all(hits == 1 and compiled == 0 for hits, compiled in origin.values()), origin
    lines, origin = probe(tmp_path, "default")
    assert lines[0].startswith(f"lipstream: loading the compiled engine kernels from {tmp_path}")
    assert all(hits == 1 and compiled == 0 for hits, compiled in origin.values()), origin


def test_the_plan_compiles_every_kernel_once() -> None:
    from lipstream.core import warm
    from lipstream.server import warmup

    planned = [name for group in warmup.PLAN for name in group]
    assert sorted(planned) == sorted(warm.WARM_UP_STEPS), planned
