"""The service's sub-commands: ``serve``, ``stream``, ``subscribe``, ``token``, ``healthcheck``.

Each ``run_*`` returns the exit code: 0 success, 2 bad input or usage (one line on
stderr), 1 other failure (server unreachable, unhealthy).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import sys
import urllib.error
import urllib.request
from typing import Any

from lipstream import config as config_mod
from lipstream.analyze_cmd import FIELDS_EPILOG, add_settings_options
from lipstream.core.errors import InvalidInput
from lipstream.core.settings import StreamSettings
from lipstream.server.auth import Role, make_token

log = logging.getLogger("lipstream")

DEFAULT_URL = "ws://127.0.0.1:8765"
DEFAULT_HEALTH_URL = "http://127.0.0.1:8765/healthz"


def register(sub: Any) -> None:
    """Add the service commands to the ``lipstream`` parser's sub-parsers."""
    p = sub.add_parser("serve", help="run the WebSocket service")
    p.add_argument("--host", help="bind address (default 127.0.0.1; env LIPSTREAM_SERVER_HOST)")
    p.add_argument("--port", type=int, help="port (default 8765; 0 = any free port)")
    p.add_argument("--config", metavar="FILE", help="TOML config file (env LIPSTREAM_CONFIG)")
    p.add_argument("--broker", metavar="URL", help="'memory' (default) or redis://host:port/db")
    p.add_argument("--workers", type=int, help="processes sharing the port (default 1)")
    p.add_argument(
        "--log-level",
        choices=("debug", "info", "warning", "error"),
        help="log detail on stderr (default info; env LIPSTREAM_SERVER_LOG_LEVEL)",
    )
    p.add_argument(
        "--trusted-proxies",
        metavar="ADDR[,NET...]",
        help="reverse proxies (addresses or CIDR) whose X-Forwarded-For / Forwarded names the "
        "client for the per-address limit (default: none; env LIPSTREAM_SERVER_TRUSTED_PROXIES)",
    )
    p.set_defaults(func=run_serve)

    p = sub.add_parser(
        "stream",
        help="stream a WAV file through the service; write analyze JSON",
        description="Send a WAV file to a running service as a live stream and write what "
        "comes back as the analyze JSON (byte for byte what `lipstream analyze` writes).",
        epilog=FIELDS_EPILOG,
    )
    p.add_argument("audio", metavar="AUDIO.wav", help="WAV file (mono or stereo, PCM or float)")
    p.add_argument("--url", default=DEFAULT_URL, help=f"service URL (default {DEFAULT_URL})")
    p.add_argument(
        "--realtime",
        action="store_true",
        help="pace the audio at its own rate, as a microphone would (default: as fast as "
        "the service takes it)",
    )
    p.add_argument(
        "-o", "--output", metavar="OUT.json", help="write the JSON here (default stdout)"
    )
    add_settings_options(
        p,
        set_help="tuning parameter sent as start.tuning, e.g. --set tau1=0.02 "
        "--set smoothing=9 (repeatable; as lipstream analyze --set)",
        outputs_help="frame fields asked of the server (start.outputs) and written",
    )
    p.add_argument(
        "--room", help="also publish into this room (subscribers of the room see the frames)"
    )
    p.add_argument(
        "--token", help="publish token, if the service has auth on (see `lipstream token`)"
    )
    p.add_argument(
        "--chunk-ms", type=float, default=100.0, help="audio per message in ms (default 100)"
    )
    p.add_argument(
        "--mouths",
        action="store_true",
        help="ask for one 'mouths' message per audio message (PROTOCOL.md §Mouths)",
    )
    p.add_argument(
        "--whip",
        metavar="URL",
        help="publish over WebRTC instead, to this WHIP endpoint "
        "(http://127.0.0.1:8765/v1/whip): the audio as Opus at --bitrate, in real time, "
        "the frames back on a data channel (PROTOCOL.md §WHIP); --url, --chunk-ms and "
        "--realtime do not apply",
    )
    p.add_argument(
        "--bitrate",
        type=int,
        default=32000,
        help="Opus bitrate of --whip, in bit/s (default 32000)",
    )
    p.set_defaults(func=run_stream)

    p = sub.add_parser(
        "subscribe",
        help="print a room's mouth states as JSON lines",
        description="Subscribe to a room and print every message as one JSON line "
        "(subscribed first, once the subscription is open; then the room's started, mouth, "
        "dropped, ended ...), until the service closes or --count mouth states.",
        epilog=FIELDS_EPILOG,
    )
    p.add_argument("--url", default=DEFAULT_URL, help=f"service URL (default {DEFAULT_URL})")
    p.add_argument("--room", required=True, help="room to subscribe to")
    p.add_argument(
        "--token", help="subscribe token, if the service has auth on (see `lipstream token`)"
    )
    p.add_argument("--count", type=int, help="stop after this many mouth states")
    p.set_defaults(func=run_subscribe)

    p = sub.add_parser(
        "token",
        help="print a token the service accepts (auth on: auth.secret set)",
        description="Print a signed token (JWT, HS256) for one room and role, made with the "
        "service's auth.secret: from LIPSTREAM_AUTH_SECRET or the [auth] secret of the "
        "config file, as `lipstream serve` reads them. Clients send it as "
        "`Authorization: Bearer TOKEN` or ?token=TOKEN.",
    )
    p.add_argument("--room", required=True, help="the room the token is for")
    p.add_argument(
        "--role",
        required=True,
        choices=[r.value for r in Role],
        help="publish: may publish into the room; subscribe: may subscribe to it",
    )
    p.add_argument(
        "--ttl",
        type=float,
        default=3600.0,
        metavar="SECONDS",
        help="valid for this long (default 3600)",
    )
    p.add_argument("--config", metavar="FILE", help="TOML config file (env LIPSTREAM_CONFIG)")
    p.set_defaults(func=run_token)

    p = sub.add_parser(
        "healthcheck", help="exit 0 if the service answers /healthz (for containers)"
    )
    p.add_argument(
        "--url", default=DEFAULT_HEALTH_URL, help=f"URL to ask (default {DEFAULT_HEALTH_URL})"
    )
    p.add_argument(
        "--timeout", type=float, default=3.0, help="seconds to wait for the answer (default 3)"
    )
    p.set_defaults(func=run_healthcheck)


def _fail(message: str, code: int = 2) -> int:
    print(f"lipstream: {message}", file=sys.stderr)
    return code


def _bad_url(url: str) -> str | None:
    """Why ``--url`` is not a WebSocket URL the client can open, or None."""
    from urllib.parse import urlsplit

    try:
        u = urlsplit(url)
        u.port  # noqa: B018 (raises ValueError on a bad port)
    except ValueError as exc:
        return f"--url {url!r} is not a URL ({exc})"
    if u.scheme not in ("ws", "wss"):
        hint = f"; did you mean {'ws' + url[4:]!r}?" if u.scheme in ("http", "https") else ""
        return f"--url {url!r} must be a ws:// or wss:// URL{hint}"
    if not u.hostname:
        return f"--url {url!r} names no host"
    return None


#: Refusals that are the user's input (a setting, the room, the token), hence exit code 2.
_BAD_INPUT_CODES = ("bad_settings", "bad_audio", "malformed", "unauthorized", "forbidden")


def _refusal_exit(exc: Exception) -> int:
    """Exit code of a :class:`~lipstream.client.ClientError`: 2 for the user's input (an
    HTTP 4xx refusal of the handshake, or a bad-input error code), else 1."""
    from lipstream import client

    assert isinstance(exc, client.ClientError)
    if exc.status is not None:
        return 2 if 400 <= exc.status < 500 else 1
    return 2 if exc.code in _BAD_INPUT_CODES else 1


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
                "trusted_proxies": args.trusted_proxies,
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
    from lipstream.server.process import serve_process

    return serve_process(cfg)


# --------------------------------------------------------------------------- stream


def run_stream(args: argparse.Namespace) -> int:
    from lipstream import client

    if args.chunk_ms <= 0:
        return _fail(f"--chunk-ms={args.chunk_ms!r} must be > 0")
    if (why := _bad_url(args.url)) is not None:
        return _fail(why)
    from lipstream.analyze_cmd import settings_from_args
    from lipstream.wavfile import read_wav

    try:
        settings = settings_from_args(args)
        samples, sr = read_wav(args.audio)
    except InvalidInput as exc:
        return _fail(str(exc))
    if args.whip:
        return _stream_whip(args, samples, sr, settings)
    try:
        result = asyncio.run(
            client.stream_samples(
                args.url,
                samples,
                sr,
                settings,
                chunk_samples=max(1, round(args.chunk_ms * sr / 1000)),
                mouths=args.mouths,
                realtime=args.realtime,
                room=args.room,
                token=args.token,
            )
        )
    except client.ClientError as exc:
        return _fail(f"server refused the stream: {exc}", _refusal_exit(exc))
    except (OSError, TimeoutError) as exc:
        return _fail(f"cannot reach {args.url}: {exc}", 1)
    except Exception as exc:  # websockets' other handshake failures
        return _fail(f"cannot stream to {args.url}: {exc}", 1)
    # Byte for byte what `lipstream analyze` writes.
    from lipstream.output import write_output

    text = json.dumps(result.analyze_json(), separators=(",", ":")) + "\n"
    return write_output(args.output, [text.encode("utf-8")], "stream")


def _stream_whip(args: argparse.Namespace, samples: Any, sr: int, settings: StreamSettings) -> int:
    """``stream --whip URL``: the file as Opus over WebRTC; the analyze JSON of what came back."""
    from lipstream import client, whip_client
    from lipstream.core.protocol import Start

    x48 = whip_client.file_samples(samples, sr)
    query = settings.to_query()  # the query /v1/whip reads back as these settings
    if args.room:
        query["room"] = args.room
    try:
        result = asyncio.run(
            whip_client.publish(
                args.whip, x48, bitrate=args.bitrate, settings=query, token=args.token
            )
        )
    except whip_client.WhipError as exc:
        return _fail(f"server refused the stream: {exc}", 2 if 400 <= exc.status < 500 else 1)
    except (OSError, TimeoutError) as exc:
        return _fail(f"cannot publish to {args.whip}: {exc!r}", 1)
    started = result.started
    assert started is not None and result.ended is not None
    # as asked (started.settings' tuning is every value in effect)
    start = Start(started.sample_rate, settings=settings)
    doc = client.StreamResult(
        start, started, result.frames, result.ended, result.ended.samples
    ).analyze_json()
    text = json.dumps(doc, separators=(",", ":")) + "\n"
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

    if (why := _bad_url(args.url)) is not None:
        return _fail(why)

    async def go() -> None:
        n = 0
        # `subscribed` first (the subscription is open), then the room's messages.
        async for m in client.subscribe(
            args.url, args.room, format="json", token=args.token, subscribed=True
        ):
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
        return _fail(f"subscription refused: {exc}", _refusal_exit(exc))
    except BrokenPipeError:
        raise  # stdout's reader went away: lipstream.cli.main ends quietly
    except (OSError, TimeoutError) as exc:
        return _fail(f"cannot reach {args.url}: {exc}", 1)
    except Exception as exc:
        return _fail(f"cannot subscribe at {args.url}: {exc}", 1)
    return 0


# --------------------------------------------------------------------------- token


def run_token(args: argparse.Namespace) -> int:
    if not (args.ttl > 0 and args.ttl < float("inf")):
        return _fail(f"--ttl={args.ttl!r} must be a positive number of seconds")
    try:
        cfg = config_mod.load(file=args.config)
    except config_mod.ConfigError as exc:
        return _fail(str(exc))
    if cfg.auth.secret is None:
        return _fail(
            "no auth.secret to sign with: set LIPSTREAM_AUTH_SECRET or [auth] secret in the "
            "config file (the same the service reads)"
        )
    print(make_token(cfg.auth.secret, args.room, args.role, ttl_s=args.ttl))
    return 0


# --------------------------------------------------------------------------- healthcheck


def run_healthcheck(args: argparse.Namespace) -> int:
    try:
        with urllib.request.urlopen(args.url, timeout=args.timeout) as resp:
            ok = resp.status == 200
    except (urllib.error.URLError, OSError, ValueError) as exc:
        return _fail(f"unhealthy: {args.url}: {exc}", 1)
    return 0 if ok else _fail(f"unhealthy: {args.url}", 1)
