"""The service's sub-commands: ``serve``, ``stream``, ``subscribe``, ``healthcheck``.

Each ``run_*`` returns the exit code: 0 success, 2 bad input or usage (one line on
stderr), 1 other failure (server unreachable, unhealthy).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import logging
import signal
import sys
import urllib.error
import urllib.request
from typing import Any

from lipstream import config as config_mod
from lipstream.core.errors import InvalidInput
from lipstream.core.params import DEFAULT_FPS, FILTERS, GENDERS

log = logging.getLogger("lipstream")

DEFAULT_HEALTH_URL = "http://127.0.0.1:8765/healthz"


def register(sub: Any) -> None:
    """Add the service commands to the ``lipstream`` parser's sub-parsers."""
    p = sub.add_parser("serve", help="run the WebSocket service")
    p.add_argument("--host", help="bind address (default 127.0.0.1; env LIPSTREAM_SERVER_HOST)")
    p.add_argument("--port", type=int, help="port (default 8765; 0 = any free port)")
    p.add_argument("--config", metavar="FILE", help="TOML config file (env LIPSTREAM_CONFIG)")
    p.add_argument("--broker", metavar="URL", help="'memory' (default) or redis://host:port/db")
    p.add_argument("--workers", type=int, help="processes sharing the port (default 1)")
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"))
    p.set_defaults(func=run_serve)

    p = sub.add_parser("stream", help="stream a WAV file through the service; write analyze JSON")
    p.add_argument("audio", metavar="AUDIO.wav")
    p.add_argument("--url", default="ws://127.0.0.1:8765", help="service URL (ws://host:port)")
    p.add_argument("--realtime", action="store_true", help="pace the audio at its own rate")
    p.add_argument(
        "-o", "--output", metavar="OUT.json", help="write the JSON here (default stdout)"
    )
    _analysis_args(p)
    p.add_argument("--room", help="publish into this room")
    p.add_argument("--token", help="auth token (if the service has auth on)")
    p.add_argument("--chunk-ms", type=float, default=100.0, help="audio per message (default 100)")
    p.set_defaults(func=run_stream)

    p = sub.add_parser("subscribe", help="print a room's mouth states as JSON lines")
    p.add_argument("--url", default="ws://127.0.0.1:8765")
    p.add_argument("--room", required=True)
    p.add_argument("--token")
    p.add_argument("--count", type=int, help="stop after this many mouth states")
    p.set_defaults(func=run_subscribe)

    p = sub.add_parser(
        "healthcheck", help="exit 0 if the service answers /healthz (for containers)"
    )
    p.add_argument("--url", default=DEFAULT_HEALTH_URL)
    p.add_argument("--timeout", type=float, default=3.0)
    p.set_defaults(func=run_healthcheck)


def _analysis_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fps", type=int, default=DEFAULT_FPS)
    p.add_argument("--gender", default="auto", choices=GENDERS)
    p.add_argument("--lookahead-ms", type=float, default=None)
    p.add_argument("--filter", default="streaming", choices=FILTERS)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="tuning parameter sent as start.tuning, e.g. --set tau1=0.02 --set smoothing=9 "
        "(repeatable; as lipstream analyze --set)",
    )


def _fail(message: str, code: int = 2) -> int:
    print(f"lipstream: {message}", file=sys.stderr)
    return code


# --------------------------------------------------------------------------- serve


def load_serve_config(args: argparse.Namespace) -> config_mod.Config:
    return config_mod.load(
        file=args.config,
        overrides={
            "server": {
                "host": args.host,
                "port": args.port,
                "workers": args.workers,
                "log_level": args.log_level,
            },
            "broker": {"url": args.broker},
        },
    )


def run_serve(args: argparse.Namespace) -> int:
    try:
        cfg = load_serve_config(args)
    except config_mod.ConfigError as exc:
        return _fail(str(exc))
    logging.basicConfig(
        level=cfg.server.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    if cfg.server.workers > 1:
        from lipstream.server.workers import supervise

        return supervise(cfg)
    return serve_process(cfg)


def serve_process(cfg: config_mod.Config, worker: int | None = None) -> int:
    """Run one server process until SIGTERM/SIGINT; returns the exit code."""
    try:
        asyncio.run(_serve(cfg, worker))
    except OSError as exc:
        return _fail(f"cannot listen on {cfg.server.host}:{cfg.server.port}: {exc.strerror}", 1)
    return 0


async def _serve(cfg: config_mod.Config, worker: int | None) -> None:
    from lipstream.core import kernels
    from lipstream.server.app import App

    # Compile (or load from the cache) the engine's numba kernels before listening, so
    # that no session waits for them.
    kernels.warm_up()
    app = App(cfg, worker=0 if worker is None else worker)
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
    print(
        f"lipstream: listening on http://{cfg.server.host}:{app.port}{who} "
        f"broker={cfg.broker.kind}",
        file=sys.stderr,
        flush=True,
    )
    await stop.wait()
    await app.shutdown()


# --------------------------------------------------------------------------- stream


def run_stream(args: argparse.Namespace) -> int:
    from lipstream import client

    if args.chunk_ms <= 0:
        return _fail(f"--chunk-ms={args.chunk_ms!r} must be > 0")
    from lipstream.analyze_cmd import parse_setting
    from lipstream.wavfile import read_wav

    try:
        tuning = dict(parse_setting(s) for s in args.set)
        samples, sr = read_wav(args.audio)
    except InvalidInput as exc:
        return _fail(str(exc))
    try:
        result = asyncio.run(
            client.stream_samples(
                args.url,
                samples,
                sr,
                fps=args.fps,
                gender=args.gender,
                filter=args.filter,
                lookahead_ms=args.lookahead_ms,
                tuning=tuning,
                chunk_samples=max(1, round(args.chunk_ms * sr / 1000)),
                realtime=args.realtime,
                room=args.room,
                token=args.token,
            )
        )
    except client.ClientError as exc:
        bad_input = exc.code in (
            "bad_settings",
            "bad_audio",
            "malformed",
            "unauthorized",
            "forbidden",
        )
        return _fail(f"server refused the stream: {exc}", 2 if bad_input else 1)
    except (OSError, TimeoutError) as exc:
        return _fail(f"cannot reach {args.url}: {exc}", 1)
    except Exception as exc:  # websockets InvalidStatus etc.: the handshake was refused
        return _fail(f"cannot stream to {args.url}: {exc}", 1)
    # Byte for byte what `lipstream analyze` writes.
    text = json.dumps(result.analyze_json(), separators=(",", ":")) + "\n"
    if args.output:
        with open(args.output, "w", encoding="utf-8") as fh:
            fh.write(text)
    else:
        sys.stdout.write(text)
    return 0


# --------------------------------------------------------------------------- subscribe


def run_subscribe(args: argparse.Namespace) -> int:
    from lipstream import client
    from lipstream.core.protocol import Mouth

    async def go() -> None:
        n = 0
        async for m in client.subscribe(args.url, args.room, format="json", token=args.token):
            sys.stdout.write(json.dumps(m.to_dict(), separators=(",", ":")) + "\n")
            sys.stdout.flush()
            if isinstance(m, Mouth):
                n += 1
                if args.count is not None and n >= args.count:
                    return

    try:
        with contextlib.suppress(KeyboardInterrupt):
            asyncio.run(go())
    except client.ClientError as exc:
        return _fail(f"subscription refused: {exc}", 2)
    except (OSError, TimeoutError) as exc:
        return _fail(f"cannot reach {args.url}: {exc}", 1)
    except Exception as exc:
        return _fail(f"cannot subscribe at {args.url}: {exc}", 1)
    return 0


# --------------------------------------------------------------------------- healthcheck


def run_healthcheck(args: argparse.Namespace) -> int:
    try:
        with urllib.request.urlopen(args.url, timeout=args.timeout) as resp:
            ok = resp.status == 200
    except (urllib.error.URLError, OSError, ValueError) as exc:
        return _fail(f"unhealthy: {args.url}: {exc}", 1)
    return 0 if ok else _fail(f"unhealthy: {args.url}", 1)
