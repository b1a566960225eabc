"""The ``lipstream`` command.

Sub-commands register themselves here; each one's work lives in the module named
next to it, so this file stays a thin argument parser:

* ``analyze``   — :mod:`lipstream.analyze_cmd` (file → JSON / export formats)
* ``serve``, ``stream``, ``subscribe``, ``healthcheck`` — :mod:`lipstream.server.commands`

Exit codes: 0 success, 2 bad input or usage (one clear line on stderr), 1 other failure.
"""

from __future__ import annotations

import argparse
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
    "unreachable, unhealthy)."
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


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    code: int = args.func(args)
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
