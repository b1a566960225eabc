"""What the default server loads before it listens: none of what only some configurations
or sessions use (redis-py for a Redis broker, aiortc and PyAV for WHIP and Opus, PyJWT for
tokens), nor scipy.fft. Their imports cost a warm start about a second on a busy machine
(``python -m bench.startup``). A test of which modules are imported, in a fresh child
process, not a timing test."""

from __future__ import annotations

import subprocess
import sys

from harness import deadline

#: Never imported by the default server (in-memory broker, auth off); scipy.fft is
#: rocket-fft's, which the kernels import without it (lipstream.core.kernels); the client
#: is for the client commands (``vmc``'s options are in the parser, its client is not).
NEVER = ("redis", "lipstream.server.redis_broker", "jwt", "scipy.fft", "scipy.special",
         "lipstream.client")  # fmt: skip
#: Imported after the server listens (:func:`lipstream.server.app.later_modules`), not before.
LATER = ("aiortc", "aioice", "av", "lipstream.server.whip", "lipstream.server.opus")


def child(code: str) -> None:
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=deadline(120),
        check=False,
    )
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]


def loaded(names: tuple[str, ...]) -> str:
    """Code for the child: the names of ``names`` in ``sys.modules``."""
    return f"sorted(m for m in {names!r} if m in sys.modules)"


def test_the_parser_and_the_server_import_no_optional_part() -> None:
    """What ``lipstream serve`` imports before it starts the server: the command line's
    parser (every command's options: none of the clients) and the server."""
    child(
        "import sys\n"
        "import lipstream.cli\n"
        "lipstream.cli.build_parser()\n"
        "import lipstream.server.app\n"
        f"assert not {loaded(NEVER + LATER)}, {loaded(NEVER + LATER)}\n"
    )


def test_the_default_server_listens_before_importing_webrtc_and_never_imports_redis() -> None:
    child(
        "import asyncio, sys\n"
        "from lipstream.config import Config\n"
        "from lipstream.server.app import App\n"
        "async def main():\n"
        "    app = App(Config().with_(server={'host': '127.0.0.1', 'port': 0}))\n"
        f"    assert not {loaded(NEVER + LATER)}, {loaded(NEVER + LATER)}\n"
        "    await app.start()\n"
        "    assert app.port > 0\n"
        "    await app.loaded()\n"
        f"    assert {loaded(LATER)} == sorted({LATER!r}), {loaded(LATER)}\n"
        "    assert app.whip is not None\n"
        f"    assert not {loaded(NEVER)}, {loaded(NEVER)}\n"
        "    await app.shutdown()\n"
        "asyncio.run(main())\n"
    )
