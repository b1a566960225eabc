"""One server process: its event loop, the engine's warm-up, the :class:`App`, and the
signals that drain it.

``lipstream serve`` runs :func:`serve_process` in its own process, or, with
``--workers N``, in each of N processes (:mod:`lipstream.server.workers`).  The server
itself (and the engine with it) is imported when the process starts serving, not when
this module is: the client commands beside ``serve`` load none of it.
"""

from __future__ import annotations

import asyncio
import gc
import signal
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

from lipstream import config as config_mod

if TYPE_CHECKING:
    from lipstream.core.protocol import SessionFactory


def loop_factory(choice: str) -> Callable[[], asyncio.AbstractEventLoop] | None:
    """``server.event_loop`` → the event loop factory (None: asyncio's default loop).

    ``auto`` takes uvloop when it is importable; ``uvloop`` insists on it.
    """
    if choice == "asyncio":
        return None
    try:
        import uvloop
    except ImportError:
        if choice == "uvloop":
            raise config_mod.ConfigError(
                "server.event_loop='uvloop' but uvloop is not installed "
                "(pip install 'lipstream[uvloop]')"
            ) from None
        return None
    factory: Callable[[], asyncio.AbstractEventLoop] = uvloop.new_event_loop
    return factory


def serve_process(
    cfg: config_mod.Config,
    worker: int | None = None,
    *,
    session_factory: SessionFactory | None = None,
) -> int:
    """Run one server process until SIGTERM/SIGINT; returns the exit code.

    ``session_factory`` replaces the engine (``bench/load.py``'s do-nothing engine).
    """
    try:
        factory = loop_factory(cfg.server.event_loop)
    except config_mod.ConfigError as exc:
        print(f"lipstream: {exc}", file=sys.stderr)
        return 2
    try:
        with asyncio.Runner(loop_factory=factory) as runner:
            runner.run(_serve(cfg, worker, session_factory))
    except OSError as exc:
        print(
            f"lipstream: cannot listen on {cfg.server.host}:{cfg.server.port}: {exc.strerror}",
            file=sys.stderr,
        )
        return 1
    return 0


async def _serve(
    cfg: config_mod.Config, worker: int | None, session_factory: SessionFactory | None = None
) -> None:
    from lipstream.core.protocol import default_session_factory
    from lipstream.server import warmup
    from lipstream.server.app import App

    # Compile (or load from the cache) the engine's numba kernels before listening, so
    # that no session waits for them; it says so on stderr, with the time it took.
    warmup.prepare()
    app = App(
        cfg,
        worker=0 if worker is None else worker,
        session_factory=session_factory or default_session_factory,
    )
    await app.start()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    # SIGTERM: orchestrators' "please stop"; SIGINT: Ctrl-C. Both drain gracefully.
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    who = "" if worker is None else f" (worker {worker})"
    # Everything allocated so far (modules, numpy, tables, the app) lives as long as the
    # process: move it out of the collector's reach, so a full collection, which would
    # land inside some chunk's processing, walks only the sessions' own objects.
    gc.collect()
    gc.freeze()
    # Tests and scripts read this line to learn the port when --port 0.
    loop_name = type(loop).__module__.split(".")[0]  # "asyncio" or "uvloop"
    print(
        f"lipstream: listening on http://{cfg.server.host}:{app.port}{who} "
        f"broker={cfg.broker.kind} loop={loop_name}",
        file=sys.stderr,
        flush=True,
    )
    await stop.wait()
    await app.shutdown()
