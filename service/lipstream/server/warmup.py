"""The engine's numba kernels, ready before ``lipstream serve`` listens: said, parallel, timed.

numba compiles the kernels of :mod:`lipstream.core.kernels` on first use and caches them
on disk; from the cache they load in under half a second. Only the first start of an
install (an empty cache) compiles, and one process compiling them one after another takes
about 14 s on a quiet 2-core machine (19 s of CPU at load 4). So :func:`prepare`:

* says on stderr what it is doing, before (compiling or loading, and where the cache is)
  and after (how long it took);
* when some kernels are not in the cache and the machine has a core free for each of
  :data:`PLAN`'s independent groups but the one this process runs on, compiles the
  groups in parallel processes, each writing the cache, then loads them all here from
  the cache (the larger group about half the CPU of all: the groups pay their own
  imports and numba set-up, so on a busy machine parallel processes would only slow
  each other down);
* otherwise (busy or one core, or no cache: a read-only install, where
  :data:`kernels.CACHED` is False) compiles here, one after another.

``--workers N`` runs this once before starting its workers, in a process of its own
(:func:`fill_cache`), so N workers do not compile the same kernels N times at once.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any, TextIO

#: Groups of :data:`lipstream.core.warm.WARM_UP_STEPS` that can compile in separate
#: processes, about equal in CPU. Each step's callees compile with it, so steps that
#: share callees stay together (the viseme stage's; the key rule's, ``level_keys``, which
#: ``labial_push`` calls). CPU seconds of each step compiled one after another in one
#: process, at load 4 on 2 cores: analyse_rows 3.9, labial_push 2.2, track 1.3,
#: set_weights 1.1, level_keys 0.9 (9.5 in all); viseme_labels 6.2, elt_push 1.5,
#: viseme_cues 1.1, viseme_stage 0.9, cue_z 0.3 (9.9).
PLAN: tuple[tuple[str, ...], ...] = (
    ("analyse_rows", "level_keys", "labial_push", "track", "set_weights"),
    ("viseme_cues", "cue_z", "viseme_stage", "viseme_labels", "elt_push"),
)


def _cached(dispatcher: Any) -> bool | None:
    """Whether numba's disk cache holds a compiled version of ``dispatcher``'s current
    source (None: cannot tell). numba has no public call for this: its cache index is
    read here; any change there makes the answer None, and :func:`prepare` then simply
    compiles in this process."""
    try:
        cache = dispatcher._cache
        if type(cache).__name__ == "NullCache":
            return False
        return bool(cache._cache_file._load_index())
    except Exception:
        return None


def _free_cores() -> float:
    """Cores not busy now: the core count less the 1-minute load average."""
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):  # no load average on this platform: assume busy
        return 0.0
    return (os.cpu_count() or 1) - load


def _compile(names: tuple[str, ...]) -> None:
    from lipstream.core import warm

    warm.warm_up(names)


def fill_cache() -> None:
    """:func:`prepare` without loading (the target of ``--workers N``' warm-up process)."""
    prepare(load=False)


def prepare(out: TextIO = sys.stderr, *, load: bool = True) -> float:
    """Compile what the cache lacks, then (``load``) load every kernel into this process;
    returns the seconds it took. ``load=False`` (``--workers N``' supervisor) only fills
    the cache, for the workers to load."""
    t0 = time.perf_counter()
    from lipstream.core import kernels, warm

    cold = [n for n, (d, _) in warm.WARM_UP_STEPS.items() if _cached(d) is not True]
    groups = [g for g in (tuple(n for n in grp if n in cold) for grp in PLAN) if g]
    where = kernels.analyse_rows.stats.cache_path if kernels.CACHED else None  # type: ignore[attr-defined]
    if not cold:
        if not load:
            return 0.0  # the cache is full: nothing to say or do
        print(f"lipstream: loading the compiled engine kernels from {where}", file=out, flush=True)
    elif kernels.CACHED and len(groups) > 1 and _free_cores() >= len(groups) - 1:
        print(
            f"lipstream: compiling the engine kernels in {len(groups)} processes "
            f"(first start only: they are cached in {where})",
            file=out,
            flush=True,
        )
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=len(groups), mp_context=ctx) as ex:
            for done in ex.map(_compile, groups):
                assert done is None
    elif where is None:
        print(
            "lipstream: compiling the engine kernels in memory (no writable cache: set "
            "NUMBA_CACHE_DIR to keep them)",
            file=out,
            flush=True,
        )
        if not load:
            return 0.0  # nothing to fill: each process compiles its own
    else:
        print(
            f"lipstream: compiling the engine kernels (first start only: they are cached "
            f"in {where})",
            file=out,
            flush=True,
        )
        if not load:
            warm.warm_up()  # fills the cache
    if load:
        warm.warm_up()
    dt = time.perf_counter() - t0
    print(f"lipstream: engine kernels ready in {dt:.1f} s", file=out, flush=True)
    return dt
