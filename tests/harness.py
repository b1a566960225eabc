"""Deadlines and child processes for every test: one scale factor, process groups, readiness.

* :func:`deadline` scales an in-test wait by ``LIPSTREAM_TEST_DEADLINE_SCALE`` (default 1;
  e.g. 3 on a loaded or slow machine).  Every wait in ``tests/`` goes through it, and so does
  the suite-wide pytest-timeout (``tests/conftest.py``), so one number moves them all.
* :func:`spawn` / :func:`aspawn` start a child in its own process group (a new session),
  so that :func:`stop` / :func:`astop` can stop it *with everything it started* (the
  workers of ``serve --workers N``, a browser's helpers): the group is signalled, the leader
  waited for with a deadline, then the group is SIGKILLed and the leader reaped. No orphan
  keeps a port or a pipe open, so a cleanup never waits forever.
* :func:`await_line` waits for a readiness line ("listening on ...") with a deadline,
  :func:`wait_until` for any condition (a PING answered, a process gone); never a sleep.
* :func:`run` / :func:`arun`: a command to its end, in its own group, bounded.

The tests import this module as ``harness`` (``tests/`` is on ``sys.path``: pytest puts the
directory of the root ``conftest.py`` there).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

#: The environment variable holding the one factor every test deadline is multiplied by.
SCALE_ENV = "LIPSTREAM_TEST_DEADLINE_SCALE"


def _scale() -> float:
    raw = os.environ.get(SCALE_ENV, "1")
    try:
        value = float(raw)
    except ValueError:
        value = -1.0
    if not value > 0:
        raise RuntimeError(f"{SCALE_ENV}={raw!r} is not a positive number")
    return value


SCALE = _scale()
# The server reads every LIPSTREAM_* variable and refuses unknown ones; this one is ours.
os.environ.pop(SCALE_ENV, None)


def deadline(seconds: float) -> float:
    """``seconds`` times the suite's deadline scale: the bound of one wait in a test."""
    return seconds * SCALE


#: Upper bound for any single wait in the tests (a hang guard, not a timing assertion).
WAIT = deadline(20.0)


def tracked_files(root: Path, suffixes: set[str], exclude: str) -> list[str]:
    """The files git tracks under ``root`` whose suffix is in ``suffixes``, as paths
    relative to it, without ``exclude`` (the asking test file itself)."""
    out = subprocess.run(
        ["git", "ls-files"],
        cwd=root,
        capture_output=True,
        text=True,
        check=True,
        timeout=deadline(60),
    ).stdout.splitlines()
    return [p for p in out if Path(p).suffix in suffixes and p != exclude]


#: Bound for a ``lipstream serve`` to print "listening on": imports, and the numba kernels
#: loaded from the cache, or compiled on a fresh clone.
START = deadline(90.0)
#: Bound for a process to exit after SIGKILL (only the kernel's work is left).
REAP = deadline(10.0)

#: The ``lipstream`` command, as this interpreter runs it.
LIPSTREAM = (sys.executable, "-m", "lipstream.cli")


# --- synchronous children (subprocess.Popen) ---------------------------------------------


def spawn(argv: Sequence[str], **kw: Any) -> subprocess.Popen[Any]:
    """``subprocess.Popen(argv, **kw)`` in a new session: its own process group."""
    kw.setdefault("stdin", subprocess.DEVNULL)
    return subprocess.Popen(list(argv), start_new_session=True, **kw)


def _killpg(pgid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, sig)


def stop(proc: subprocess.Popen[Any], sig: int = signal.SIGTERM, grace: float | None = None) -> int:
    """Stop ``proc``'s process group: ``sig`` to the group, wait up to ``grace`` (default
    :data:`WAIT`) for the leader, then SIGKILL the group (stragglers too) and reap the
    leader within :data:`REAP`. Returns the leader's exit code (negative: killed by a
    signal). Call it in ``finally``; safe to call twice."""
    if proc.poll() is None:
        _killpg(proc.pid, sig)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=WAIT if grace is None else grace)
    # The leader may be gone while the rest of its group lives on (e.g. workers).
    _killpg(proc.pid, signal.SIGKILL)
    try:
        return proc.wait(timeout=REAP)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"pid {proc.pid} did not exit {REAP} s after SIGKILL") from None


def run(
    argv: Sequence[str],
    *,
    timeout: float,
    input: str | bytes | None = None,
    capture_output: bool = False,
    **kw: Any,
) -> subprocess.CompletedProcess[Any]:
    """``subprocess.run`` in a process group of its own: at ``timeout`` (scale it with
    :func:`deadline`) the whole group is killed, grandchildren holding the pipes included,
    and the test fails; after a normal exit any process it left behind is killed too."""
    if capture_output:
        kw["stdout"] = kw["stderr"] = subprocess.PIPE
    if input is not None:
        kw["stdin"] = subprocess.PIPE
    proc = spawn(argv, **kw)
    try:
        out, err = proc.communicate(input, timeout=timeout)
    except subprocess.TimeoutExpired:
        _killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=REAP)
        raise AssertionError(
            f"{list(argv)} did not finish within {timeout} s:\n{out!r}\n{err!r}"
        ) from None
    finally:
        _killpg(proc.pid, signal.SIGKILL)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def wait_until(cond: Callable[[], bool], what: str, timeout: float | None = None) -> None:
    """Poll ``cond`` until it holds; AssertionError naming ``what`` after ``timeout``
    (default :data:`WAIT`)."""
    limit = WAIT if timeout is None else timeout
    end = time.monotonic() + limit
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"{what}: not within {limit} s")
        time.sleep(0.02)


def running(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie (an orphan's exit status waits
    for its new parent to reap it: it no longer runs, holds no port)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            stat = fh.read()
    except FileNotFoundError:
        return False
    # pid (comm) state ...; comm may hold spaces and parentheses.
    return stat[stat.rindex(b")") + 2 :].split()[0] != b"Z"


# --- asyncio children -------------------------------------------------------------------


async def aspawn(*argv: str, **kw: Any) -> asyncio.subprocess.Process:
    """``asyncio.create_subprocess_exec(*argv, **kw)`` in its own process group."""
    kw.setdefault("stdin", asyncio.subprocess.DEVNULL)
    return await asyncio.create_subprocess_exec(*argv, start_new_session=True, **kw)


async def astop(
    p: asyncio.subprocess.Process, sig: int = signal.SIGTERM, grace: float | None = None
) -> int:
    """:func:`stop` for an asyncio child: ``sig`` to the group, wait, SIGKILL the group."""
    if p.returncode is None:
        _killpg(p.pid, sig)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(p.wait(), WAIT if grace is None else grace)
    _killpg(p.pid, signal.SIGKILL)
    try:
        # wait() also waits for the pipes to close: with the whole group dead, they do.
        return await asyncio.wait_for(p.wait(), REAP)
    except TimeoutError:
        raise AssertionError(f"pid {p.pid} did not exit {REAP} s after SIGKILL") from None


async def arun(
    *argv: str, timeout: float | None = None, **kw: Any
) -> tuple[int, bytes | None, bytes | None]:
    """Run ``argv`` to the end in its own process group: (exit code, stdout, stderr) for
    the pipes asked for in ``kw``. Fails after ``timeout`` (default :data:`WAIT`); the
    group is stopped whatever happens."""
    p = await aspawn(*argv, **kw)
    try:
        out, err = await asyncio.wait_for(p.communicate(), WAIT if timeout is None else timeout)
    finally:
        await astop(p, signal.SIGKILL)
    assert p.returncode is not None
    return p.returncode, out, err


async def await_line(
    stream: asyncio.StreamReader, pattern: str, timeout: float | None = None
) -> tuple[re.Match[str], list[str]]:
    """Read lines until one matches ``pattern``; (the match, the lines read). Fails on EOF
    or after ``timeout`` (default :data:`WAIT`), showing what was read."""
    rx, seen = re.compile(pattern), []
    limit = WAIT if timeout is None else timeout
    try:
        async with asyncio.timeout(limit):
            while True:
                line = (await stream.readline()).decode(errors="replace")
                if not line:
                    raise AssertionError(f"EOF before a line matching {pattern!r}: {seen}")
                seen.append(line.rstrip("\n"))
                if m := rx.search(line):
                    return m, seen
    except TimeoutError:
        raise AssertionError(f"no line matching {pattern!r} within {limit} s: {seen}") from None


# --- test speech --------------------------------------------------------------------------


def espeak_wav(tmp: Path, text: str, voice: str = "en-us") -> Path:
    """Synthesise ``text`` with espeak-ng into ``tmp``; fails (never skips) if it is
    missing. Here, not in conftest.py: ``from conftest import`` gets whichever conftest
    module was imported last (tests/server/conftest.py in a whole-suite run)."""
    exe = shutil.which("espeak-ng")
    assert exe, "espeak-ng is required by the tests (apt-get install espeak-ng)"
    out = tmp / f"{abs(hash((text, voice)))}.wav"
    subprocess.run([exe, "-v", voice, "-w", str(out), text], check=True, timeout=deadline(60))
    return out
