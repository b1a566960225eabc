"""The ``lipstream`` command.

Sub-commands register themselves here; each one's work lives in the module named
next to it, so this file stays a thin argument parser:

* ``analyze``   — :mod:`lipstream.analyze_cmd` (file → JSON / export formats; the file
  path itself is :mod:`lipstream.files`)
* ``serve``, ``stream``, ``subscribe``, ``healthcheck`` — :mod:`lipstream.server.commands`
* ``vmc`` — :mod:`lipstream.vmc`

Building the parser loads no engine (each command imports what it runs when it runs), so
the client commands do not wait for the engine's compiled stages (``tests/test_layers.py``).

Exit codes: 0 success, 2 bad input or usage (one clear line on stderr), 1 other failure.
A reader that closes the output pipe early (``lipstream analyze a.wav | head -1``) ends
the command quietly, with 1, as Unix tools end (no traceback, nothing on stderr).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from lipstream import __version__

DESCRIPTION = (
    "Streaming lip-sync: speech audio in, mouth states out (key images, lip height, "
    "visemes). `lipstream serve` runs the service with its demo page; `lipstream analyze` "
    "works on a file without it."
)
EPILOG = (
    "`lipstream COMMAND --help` explains a command and its options. Exit codes: 0 "
    "success, 2 bad input or usage (one line on stderr), 1 other failure (service "
    "unreachable, unhealthy; the output pipe closed by its reader, quietly)."
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lipstream", description=DESCRIPTION, epilog=EPILOG)
    parser.add_argument("--version", action="version", version=f"lipstream {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    from lipstream import analyze_cmd

    analyze_cmd.register(sub)
    from lipstream.server import commands as server_commands

    server_commands.register(sub)
    from lipstream import vmc

    vmc.register(sub)
    return parser


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's last flush of what is still
    buffered for the closed pipe does not print "Exception ignored ... BrokenPipeError"."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # no file descriptor behind sys.stdout (tests)
        pass


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.func(args)
    except BrokenPipeError:
        # The reader of our stdout went away (`| head -1`): stop, quietly, as Unix tools do.
        _silence_stdout()
        return 1
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
