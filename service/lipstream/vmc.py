"""``lipstream vmc``: a room's mouth states as VMC protocol OSC messages, for VRM avatars.

    lipstream vmc --url ws://127.0.0.1:8765 --room stage-1 --to 127.0.0.1:39539

VSeeFace, Warudo, VMagicMirror and other VMC "performer" receivers take blendshape
values over OSC/UDP (https://protocol.vmc.info): any number of
``/VMC/Ext/Blend/Val (string name, float value)`` followed by one
``/VMC/Ext/Blend/Apply``, which makes them take effect together. For every mouth
state this bridge sends the five VRM vowel blendshapes, in this order::

    /VMC/Ext/Blend/Val "A" a   (VRM 1.0 name "aa")
    /VMC/Ext/Blend/Val "I" i   ("ih")
    /VMC/Ext/Blend/Val "U" u   ("ou")
    /VMC/Ext/Blend/Val "E" e   ("ee")
    /VMC/Ext/Blend/Val "O" o   ("oh")
    /VMC/Ext/Blend/Apply

The weights come from the frame's ``oculus`` visemes when the server sends them
(aa, ih, ou, E, oh), and otherwise from the mouth opening alone (``lip_height``, or
``key / 2``), all on ``A``. When a session ends, or the bridge stops, the mouth is
closed (all five 0 + Apply) so the avatar is not left mid-word.

Guide
-----
Install: ``pip install lipstream`` (python-osc is a dependency). Then:

1. In the avatar app, turn on its VMC protocol receiver (VSeeFace, VMagicMirror and
   Warudo all have one; the default port is 39539). Let it take the mouth blendshapes
   from VMC, and turn off the app's own audio lip sync, so the two do not fight. The
   menu names differ between apps and versions. This bridge was tested against a
   python-osc receiver only, not against these apps.
2. Run ``lipstream vmc --url ws://HOST:8765 --room stage-1`` (``--to HOST:PORT`` if the
   app is elsewhere, ``--vrm 1`` for VRM 1.0 names, ``--token`` with auth on).
3. Publish speech into the room, e.g. ``lipstream stream talk.wav --room stage-1
   --realtime``, or from a browser, Unity or Godot publisher.

The bridge logs to stderr: "subscribed to room 'stage-1'", then retries with backoff
(0.5 s doubling to 10 s) whenever the service is unreachable or the connection drops.
It exits on Ctrl-C/SIGTERM, or after ``--count`` states, and closes the mouth on the way
out. ``--delay-ms`` holds every frame back, to match audio that reaches the viewers
later (for example through a call app). ``--no-pace`` sends each frame on arrival.

Theory of operation: :func:`vowel_weights` and :func:`vmc_messages` are pure (frame
dict → OSC messages). :class:`Pacer` decides when each frame is due: the first frame
of a session anchors its audio clock to the wall clock on arrival, and each later
frame is due at ``anchor + (time - first_time) + delay``, never before it arrives.
Live streams arrive on that schedule anyway; the offline filter's burst after
``end`` is played out at the audio's own rate. :func:`bridge` is the I/O loop: it
subscribes with :func:`lipstream.client.subscribe` (JSON format), reconnects with
capped exponential backoff, and sends UDP datagrams with python-osc.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
import time
from collections.abc import AsyncIterator, Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

from lipstream.core.protocol import (
    Ended,
    Error,
    Mouth,
    ProtocolError,
    ServerMessage,
    Subscribed,
    decode_server,
)

#: VMC protocol addresses (protocol.vmc.info, "Performer" / Ext.Blend).
BLEND_VAL: Final = "/VMC/Ext/Blend/Val"
BLEND_APPLY: Final = "/VMC/Ext/Blend/Apply"
#: Default VMC receiver port (VSeeFace, VMagicMirror, Warudo all listen here by default).
DEFAULT_PORT: Final = 39539

#: The five vowels in send order, each with its Oculus viseme.
VOWELS: Final[tuple[str, ...]] = ("A", "I", "U", "E", "O")
OCULUS_OF_VOWEL: Final[Mapping[str, str]] = {"A": "aa", "I": "ih", "U": "ou", "E": "E", "O": "oh"}
#: Blendshape names per VRM version (VRM 0.x preset names; VRM 1.0 expression names).
VRM_NAMES: Final[Mapping[str, Mapping[str, str]]] = {
    "0": {"A": "A", "I": "I", "U": "U", "E": "E", "O": "O"},
    "1": {"A": "aa", "I": "ih", "U": "ou", "E": "ee", "O": "oh"},
}

OscMessage = tuple[str, list[Any]]


def mouth_open(frame: Mapping[str, Any]) -> float:
    """Mouth opening in [0, 1]: ``lip_height`` if present, else ``key / 2``, else 0."""
    if isinstance(frame.get("lip_height"), (int, float)):
        return _clip(float(frame["lip_height"]))
    if isinstance(frame.get("key"), int):
        return _clip(frame["key"] / 2.0)
    return 0.0


def vowel_weights(frame: Mapping[str, Any]) -> dict[str, float]:
    """Weights of A, I, U, E, O (0..1) for one frame dict (a ``mouth`` message or analyze frame).

    With ``oculus`` visemes the vowel weights are theirs; without, ``A`` is the mouth
    opening and the others are 0.
    """
    oculus = frame.get("oculus")
    if isinstance(oculus, Mapping):
        return {v: _clip(float(oculus.get(OCULUS_OF_VOWEL[v], 0.0))) for v in VOWELS}
    w = dict.fromkeys(VOWELS, 0.0)
    w["A"] = mouth_open(frame)
    return w


def vmc_messages(weights: Mapping[str, float], vrm: str = "0") -> list[OscMessage]:
    """The OSC messages of one mouth state: five ``Blend/Val`` then one ``Blend/Apply``."""
    names = VRM_NAMES[vrm]
    out: list[OscMessage] = [(BLEND_VAL, [names[v], float(weights.get(v, 0.0))]) for v in VOWELS]
    out.append((BLEND_APPLY, []))
    return out


def closed_messages(vrm: str = "0") -> list[OscMessage]:
    """All five vowels at 0 + Apply: the mouth at rest."""
    return vmc_messages(dict.fromkeys(VOWELS, 0.0), vrm)


def _clip(x: float) -> float:
    return 0.0 if not x > 0.0 else 1.0 if x > 1.0 else x


@dataclass
class Pacer:
    """When each frame is due, on the audio clock of its session (see the module docstring).

    ``due(session, time_s, now)`` returns the wall time (same clock as ``now``) at
    which the frame should be shown. ``delay_s`` is added to every frame, to line the
    avatar up with audio that is played back later elsewhere.
    """

    delay_s: float = 0.0
    session: str | None = None
    anchor: float = 0.0
    first_time: float = 0.0

    def due(self, session: str, time_s: float, now: float) -> float:
        if session != self.session or time_s < self.first_time:
            self.session, self.anchor, self.first_time = session, now, time_s
        return max(now, self.anchor + (time_s - self.first_time) + self.delay_s)

    def reset(self) -> None:
        self.session = None


class Sender:
    """Sends OSC messages over UDP with python-osc (one datagram per message)."""

    def __init__(self, host: str, port: int) -> None:
        from pythonosc.udp_client import SimpleUDPClient

        self._client = SimpleUDPClient(host, port)

    def __call__(self, messages: Sequence[OscMessage]) -> None:
        for address, args in messages:
            self._client.send_message(address, args)


async def bridge(
    url: str,
    room: str,
    send: Callable[[Sequence[OscMessage]], None],
    *,
    vrm: str = "0",
    token: str | None = None,
    count: int | None = None,
    pace: bool = True,
    delay_s: float = 0.0,
    backoff: tuple[float, float] = (0.5, 10.0),
    on_subscribed: Callable[[], None] | None = None,
    log: Callable[[str], None] = lambda s: None,
) -> int:
    """Subscribe to ``room`` and send each mouth state to ``send``; returns the number sent.

    Runs until ``count`` mouth states have been sent (forever if None), reconnecting
    with exponential backoff (``backoff`` = first, cap, in seconds) when the
    connection fails or closes. The mouth is closed after each session and on exit.
    """
    from websockets.exceptions import InvalidStatus, WebSocketException

    from lipstream import client

    sent = 0
    pacer = Pacer(delay_s=delay_s)
    wait = backoff[0]
    clock = time.monotonic
    try:
        while count is None or sent < count:
            try:
                async for m in _subscribe(url, room, token):
                    if isinstance(m, Subscribed):
                        log(f"subscribed to room {m.room!r}")
                        if on_subscribed is not None:
                            on_subscribed()
                    elif isinstance(m, Mouth):
                        if pace:
                            due = pacer.due(m.session, m.time, clock())
                            await asyncio.sleep(max(0.0, due - clock()))
                        send(vmc_messages(vowel_weights(m.fields), vrm))
                        sent += 1
                        wait = backoff[0]
                        if count is not None and sent >= count:
                            break
                    elif isinstance(m, Ended):
                        send(closed_messages(vrm))
                        pacer.reset()
                if count is not None and sent >= count:
                    break
                log(f"subscription to {room!r} closed; reconnecting")
            except client.ClientError as exc:
                if exc.code in ("unauthorized", "forbidden", "malformed", "bad_settings"):
                    raise
                log(f"subscription failed ({exc}); retrying in {wait:.1f} s")
            except InvalidStatus as exc:
                status = exc.response.status_code
                if 400 <= status < 500:  # the request is wrong: say why (the server's reason)
                    raise client.refusal(exc) from None
                log(f"handshake refused with HTTP {status}; retrying in {wait:.1f} s")
            except (OSError, TimeoutError, WebSocketException) as exc:
                log(f"cannot reach {url} ({exc}); retrying in {wait:.1f} s")
            await asyncio.sleep(wait)
            wait = min(backoff[1], wait * 2)
    finally:
        send(closed_messages(vrm))
    return sent


async def _subscribe(url: str, room: str, token: str | None) -> AsyncIterator[ServerMessage]:
    """Like :func:`lipstream.client.subscribe`, but yields ``subscribed`` too (to log it)."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    from lipstream import client

    query = {"room": room, "format": "json", "token": token}
    async with connect(
        client.endpoint(url, "/v1/subscribe", query), open_timeout=10.0, compression=None
    ) as ws:
        while True:
            try:
                data = await ws.recv()
            except ConnectionClosed:
                return
            try:
                m = decode_server(data)
            except ProtocolError as exc:
                raise client.ClientError("malformed", f"server sent {exc.message}") from None
            if isinstance(m, Error):
                raise client.ClientError(m.code.value, m.message, ws.close_code)
            yield m


# --------------------------------------------------------------------------- CLI


def register(sub: Any) -> None:
    """Add ``vmc`` to the ``lipstream`` parser's sub-parsers."""
    p = sub.add_parser(
        "vmc", help="send a room's mouth states to a VMC receiver (VSeeFace, Warudo, ...) over OSC"
    )
    p.add_argument("--url", default="ws://127.0.0.1:8765", help="service URL (ws://host:port)")
    p.add_argument("--room", required=True, help="room to subscribe to")
    p.add_argument(
        "--to",
        default=f"127.0.0.1:{DEFAULT_PORT}",
        metavar="HOST:PORT",
        help=f"VMC receiver (default 127.0.0.1:{DEFAULT_PORT})",
    )
    p.add_argument(
        "--vrm",
        choices=tuple(VRM_NAMES),
        default="0",
        help="blendshape names: 0 = A I U E O (VRM 0.x, default), 1 = aa ih ou ee oh (VRM 1.0)",
    )
    p.add_argument("--token", help="subscribe token (if the service has auth on)")
    p.add_argument("--delay-ms", type=float, default=0.0, help="extra delay for every frame")
    p.add_argument(
        "--no-pace",
        action="store_true",
        help="send each frame on arrival instead of at its audio time",
    )
    p.add_argument("--count", type=int, help="stop after this many mouth states")
    p.set_defaults(func=run_vmc)


def parse_target(text: str) -> tuple[str, int]:
    """``"host:port"`` → (host, port); ValueError naming the bad value."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--to={text!r} must be HOST:PORT with a port in 1..65535")
    return host.strip("[]"), int(port)


def run_vmc(args: argparse.Namespace) -> int:
    from lipstream import (
        client,
    )  # (not when the parser is built: `lipstream serve` loads none of it)

    def err(message: str) -> None:
        print(f"lipstream vmc: {message}", file=sys.stderr, flush=True)

    try:
        host, port = parse_target(args.to)
    except ValueError as exc:
        err(str(exc))
        return 2
    if args.count is not None and args.count < 1:
        err(f"--count={args.count!r} must be >= 1")
        return 2
    if not args.delay_ms >= 0:
        err(f"--delay-ms={args.delay_ms!r} must be >= 0")
        return 2
    send = Sender(host, port)
    err(f"room {args.room!r} at {args.url} -> VMC {host}:{port}")

    async def main() -> int:
        # SIGTERM/SIGINT cancel the bridge, whose `finally` closes the avatar's mouth.
        task = asyncio.current_task()
        assert task is not None
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, task.cancel)
        return await bridge(
            args.url,
            args.room,
            send,
            vrm=args.vrm,
            token=args.token,
            count=args.count,
            pace=not args.no_pace,
            delay_s=args.delay_ms / 1000.0,
            log=err,
        )

    try:
        n = asyncio.run(main())
    except (KeyboardInterrupt, asyncio.CancelledError):
        err("stopped")
        return 0
    except client.ClientError as exc:
        err(f"subscription refused: {exc}")
        return 2
    err(f"sent {n} mouth states")
    return 0
