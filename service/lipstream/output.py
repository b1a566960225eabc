"""Where a command's output goes: the file of ``-o``, or stdout (``analyze``, ``stream``).

Its own module, below both commands and :mod:`lipstream.cli` (which runs them and ends a
closed pipe quietly), so that no command imports the parser that imports it.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable


def write_output(path: str | None, chunks: Iterable[bytes], command: str) -> int:
    """Write ``chunks`` to the file ``path`` (``-o``), or to stdout; the exit code.

    A path that cannot be opened for writing is bad input (one line naming it, 2); a
    write that fails later (a full disk) is 1. A closed stdout pipe raises
    BrokenPipeError, which :func:`lipstream.cli.main` ends quietly."""
    if not path:
        sys.stdout.flush()
        sys.stdout.buffer.writelines(chunks)
        sys.stdout.buffer.flush()
        return 0
    try:
        fh = open(path, "wb")  # noqa: SIM115 (closed below, apart from the open's errors)
    except OSError as exc:
        print(f"lipstream {command}: -o {path}: cannot write ({exc.strerror})", file=sys.stderr)
        return 2
    try:
        with fh:
            fh.writelines(chunks)
    except OSError as exc:
        print(f"lipstream {command}: -o {path}: write failed ({exc.strerror})", file=sys.stderr)
        return 1
    return 0
