"""Helpers for the client tests: a real ``lipstream serve`` on a free loopback port, pipes."""

from __future__ import annotations

import contextlib
import queue
import re
import socket
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from harness import LIPSTREAM, START, deadline, spawn, stop

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "protocol" / "examples"
#: Upper bound for any single wait in these tests (a hang guard, not a timing assertion);
#: longer than elsewhere: Mono and the Godot tools start slowly.
WAIT = deadline(60.0)


class Lines:
    """Lines of a child's pipe, read on a thread so that waits are bounded."""

    def __init__(self, pipe: IO[str]) -> None:
        self.q: queue.Queue[str | None] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._pump, args=(pipe,), daemon=True).start()

    def _pump(self, pipe: IO[str]) -> None:
        for line in pipe:
            self.q.put(line.rstrip("\n"))
        self.q.put(None)

    def until(self, pattern: str, timeout: float = WAIT) -> re.Match[str]:
        """Read lines until one matches ``pattern``; AssertionError on EOF or time-out."""
        rx = re.compile(pattern)
        while True:
            try:
                line = self.q.get(timeout=timeout)
            except queue.Empty:
                raise AssertionError(f"no line matching {pattern!r}; got {self.seen}") from None
            if line is None:
                raise AssertionError(f"EOF before a line matching {pattern!r}; got {self.seen}")
            self.seen.append(line)
            m = rx.search(line)
            if m:
                return m


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def serve(port: int = 0) -> Iterator[str]:
    """Run ``lipstream serve`` on ``port`` (0: any free one); yield ``ws://127.0.0.1:PORT``."""
    proc = spawn(
        [*LIPSTREAM, "serve", "--host", "127.0.0.1", "--port", str(port)],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
    )
    assert proc.stderr is not None
    try:
        m = Lines(proc.stderr).until(r"listening on http://127\.0\.0\.1:(\d+)", START)
        yield f"ws://127.0.0.1:{m.group(1)}"
    finally:
        stop(proc)  # SIGTERM to its group, then SIGKILL
