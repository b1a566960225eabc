"""``--workers N``: N server processes sharing one port (SO_REUSEPORT), one supervisor.

The kernel spreads new connections over the workers; rooms span them only through a
shared broker (``--broker redis://...``), so with the in-memory broker a subscriber
sees only publishers of its own worker (a warning says so). Each worker drains on its
own; the supervisor forwards SIGTERM/SIGINT, waits ``drain_timeout_s`` plus a margin,
then kills what is left. If a worker dies unexpectedly the supervisor stops the rest and
exits 1, so the orchestrator restarts the whole unit (no half-alive services).

If the supervisor itself dies without that (``kill -9``, OOM killer), its workers follow:
each asks the kernel for SIGTERM when its parent dies (Linux ``prctl(PR_SET_PDEATHSIG)``)
and, on every platform, watches its end of the pipe multiprocessing keeps to the parent
(:func:`watch_parent`). Either way it drains as on SIGTERM and then exits, at the latest
``drain_timeout_s`` plus :data:`KILL_MARGIN_S` later; no orphan keeps serving the port.
"""

from __future__ import annotations

import ctypes
import dataclasses
import logging
import multiprocessing as mp
import multiprocessing.connection
import os
import signal
import socket
import sys
import threading
import time
from types import FrameType

from lipstream.config import Config
from lipstream.server.process import serve_process

log = logging.getLogger("lipstream.workers")

#: Extra time after drain_timeout_s before workers are killed.
KILL_MARGIN_S = 5.0


#: prctl(2) option: the signal this process gets when its parent dies (linux/prctl.h).
PR_SET_PDEATHSIG = 1


def die_with_parent(grace_s: float) -> None:
    """Make this process (a spawned worker) stop when its parent does: SIGTERM from the
    kernel on Linux, and :func:`watch_parent` everywhere. Exits at once if the parent is
    already gone."""
    parent = mp.parent_process()
    assert parent is not None, "die_with_parent() is for multiprocessing children"
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) != 0:
            log.warning("prctl(PR_SET_PDEATHSIG): %s", os.strerror(ctypes.get_errno()))
    # The parent may have died before prctl took effect: then nobody will signal us.
    if os.getppid() != parent.pid:
        log.error("the supervisor (pid %s) is gone; exiting", parent.pid)
        sys.exit(1)
    watch_parent(parent.sentinel, grace_s)


def watch_parent(sentinel: int, grace_s: float) -> threading.Thread:
    """A daemon thread that waits for ``sentinel`` (the parent's pipe, which reads as
    closed once the parent is gone), then sends this process SIGTERM (drain) and, if it
    is still alive ``grace_s`` later, ends it with exit code 1."""

    def watch() -> None:
        multiprocessing.connection.wait([sentinel])
        log.error("the supervisor is gone; draining and exiting")
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(grace_s)
        log.error("still running %.1f s after the supervisor died; exiting", grace_s)
        os._exit(1)

    t = threading.Thread(target=watch, name="lipstream-parent-watch", daemon=True)
    t.start()
    return t


def _fill_cache(cfg: Config) -> None:
    from lipstream.server.warmup import fill_cache

    die_with_parent(cfg.server.drain_timeout_s + KILL_MARGIN_S)
    fill_cache()


def _worker(cfg: Config, index: int) -> None:
    logging.basicConfig(
        level=cfg.server.log_level.upper(),
        format=f"%(asctime)s %(levelname)s %(name)s[w{index}]: %(message)s",
    )
    die_with_parent(cfg.server.drain_timeout_s + KILL_MARGIN_S)
    sys.exit(serve_process(cfg, worker=index))


def reserve_port(host: str, port: int) -> tuple[socket.socket, int]:
    """Bind (not listen) a SO_REUSEPORT socket: pins the port (a free one if 0) for workers."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    s = socket.socket(family, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    s.bind((host, port))
    return s, s.getsockname()[1]


def supervise(cfg: Config) -> int:
    n = cfg.server.workers
    if cfg.broker.kind == "memory":
        log.warning("--workers %d with the in-memory broker: rooms do not span workers", n)
    # A bound, non-listening socket takes no connections but keeps the port ours.
    holder, port = reserve_port(cfg.server.host, cfg.server.port)
    cfg = dataclasses.replace(cfg, server=dataclasses.replace(cfg.server, port=port))
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_worker, args=(cfg, i), name=f"lipstream-w{i}") for i in range(n)]
    stopping = False

    def on_signal(signum: int, frame: FrameType | None) -> None:
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    # The kernels compile once, into the cache, for all workers (warmup.prepare says so).
    warm = ctx.Process(target=_fill_cache, args=(cfg,), name="lipstream-warmup")
    warm.start()
    while warm.is_alive() and not stopping:
        warm.join(0.2)
    if stopping or warm.exitcode != 0:
        warm.terminate()
        warm.join()
        holder.close()
        if stopping:
            return 0
        log.error("the kernel warm-up exited with %s", warm.exitcode)
        return 1
    for p in procs:
        p.start()
    print(
        f"lipstream: supervisor of {n} workers on {cfg.server.host}:{port}",
        file=sys.stderr,
        flush=True,
    )
    code = 0
    try:
        while not stopping:
            dead = [p for p in procs if not p.is_alive()]
            if dead:
                log.error("worker %s exited with %s; stopping", dead[0].name, dead[0].exitcode)
                code = 1
                break
            time.sleep(0.2)
    finally:
        for p in procs:
            if p.is_alive() and p.pid is not None:
                p.terminate()  # SIGTERM: each worker drains
        deadline = time.monotonic() + cfg.server.drain_timeout_s + KILL_MARGIN_S
        for p in procs:
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                log.error("worker %s did not stop in time; killing", p.name)
                p.kill()
                p.join()
        holder.close()
    return code
