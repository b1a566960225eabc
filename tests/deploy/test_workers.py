"""Two workers, one Redis: a publisher on one worker, a subscriber on the other.

``lipstream serve --workers 2 --broker redis://127.0.0.1:PORT`` with a real
``redis-server`` started here. ``tests/server/test_redis.py`` already runs two workers
with several subscribers, but the kernel picks the worker for each connection. Here the
server says which worker each connection reached (``worker`` in ``subscribed`` and
``started``, PROTOCOL.md), and the test connects again until the publisher and the
subscriber are on different workers; then the subscriber must get every frame.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import urllib.request
from pathlib import Path
from typing import Any

import pytest
from deployutil import WAIT, Server, base_env, redis_server, tone
from websockets.sync.client import ClientConnection, connect

from harness import LIPSTREAM, deadline, running, spawn, stop, wait_until
from lipstream.server.workers import KILL_MARGIN_S

#: Connections tried to land on a given worker; each lands on a worker at random, so
#: missing one worker 40 times in a row has probability 2**-40.
TRIES = 40
START = json.dumps({"type": "start", "v": 1, "sample_rate": 16000, "format": "json"})


def open_on(
    url: str, first: str | None, want: set[int]
) -> tuple[contextlib.ExitStack, ClientConnection, dict[str, Any]]:
    """Connect (and send ``first``) until the server's first message names a worker in
    ``want``; returns the stack that closes the connection and that message."""
    for _ in range(TRIES):
        stack = contextlib.ExitStack()
        ws = stack.enter_context(connect(url, open_timeout=WAIT))
        if first is not None:
            ws.send(first)
        hello = json.loads(ws.recv(timeout=WAIT))
        assert hello["type"] in ("subscribed", "started"), hello
        if hello["worker"] in want:
            return stack, ws, hello
        stack.close()
    raise AssertionError(f"{TRIES} connections never reached workers {want}")


def publish(ws: ClientConnection, audio: bytes) -> list[dict[str, object]]:
    """The rest of a started session on ``ws``: its mouth messages."""
    ws.send(audio)
    ws.send(json.dumps({"type": "end"}))
    frames: list[dict[str, object]] = []
    for _ in range(10_000):  # bounded
        m = json.loads(ws.recv(timeout=WAIT))
        if m["type"] == "ended":
            return frames
        assert m["type"] == "mouth", m
        frames.append(m)
    raise AssertionError("no ended")


def received(sub: ClientConnection, session: str) -> list[dict[str, object]]:
    """The subscriber's messages of ``session`` up to its ``ended`` (others skipped)."""
    got = []
    for _ in range(10_000):  # bounded
        raw = sub.recv(timeout=WAIT)
        m = json.loads(raw)
        if m.get("session") == session:
            got.append(m)
            if m["type"] == "ended":
                return got
    raise AssertionError("subscriber never got the session's ended")


@pytest.mark.soak
def test_publisher_on_one_worker_reaches_subscriber_on_the_other(tmp_path: Path) -> None:
    redis, redis_port = redis_server(tmp_path)
    srv = None
    try:
        srv = Server(
            [
                sys.executable,
                "-m",
                "lipstream.cli",
                "serve",
                "--host",
                "127.0.0.1",
                "--port",
                "0",
                "--workers",
                "2",
                "--broker",
                f"redis://127.0.0.1:{redis_port}/0",
            ],
            base_env(),
            tmp_path / "server.log",
            listening=2,
        )
        url = f"ws://127.0.0.1:{srv.port}"
        workers = {0, 1}
        # /readyz names its worker too (and the pid, which the two must not share).
        seen: dict[int, int] = {}
        for _ in range(TRIES):
            with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/readyz", timeout=WAIT) as r:
                ready = json.loads(r.read())
            seen[ready["worker"]] = ready["pid"]
            if set(seen) == workers:
                break
        assert set(seen) == workers and len(set(seen.values())) == 2, seen

        sub_cm, sub, subscribed = open_on(f"{url}/v1/subscribe?room=w&format=json", None, workers)
        sub_worker = subscribed["worker"]
        # Publishers that land on the subscriber's worker are closed after `started`
        # (the subscriber sees their started/ended, and skips them: another session).
        pub_cm, pub, started = open_on(f"{url}/v1/publish?room=w", START, workers - {sub_worker})
        assert started["worker"] != sub_worker
        with sub_cm, pub_cm:
            frames = publish(pub, tone(1.0))
            got = received(sub, started["session"])
        assert got[0]["type"] == "started" and got[0]["worker"] == started["worker"]
        assert got[-1]["type"] == "ended"
        relayed = [m for m in got if m["type"] == "mouth"]
        assert len(frames) == 24 and relayed == frames

        srv.proc.send_signal(signal.SIGTERM)
        assert srv.proc.wait(timeout=deadline(10.0 + 2 * KILL_MARGIN_S)) == 0
        assert "Traceback" not in srv.text(), srv.text()
    finally:
        if srv is not None:
            srv.stop()
        stop(redis, signal.SIGKILL)


def port_free(port: int) -> bool:
    """Whether a plain listener (no SO_REUSEPORT) can take ``port``: nobody listens on it."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
            s.listen()
        except OSError:
            return False
    return True


def test_kill_9_of_the_supervisor_takes_its_workers_down(tmp_path: Path) -> None:
    """SIGKILL gives the supervisor no chance to stop its workers: they notice on their
    own (PR_SET_PDEATHSIG, the parent pipe), drain, exit, and free the port."""
    argv = [*LIPSTREAM, "serve", "--host", "127.0.0.1", "--port", "0", "--workers", "2"]
    srv = Server(argv, base_env(), tmp_path / "server.log", listening=2)
    try:
        pids: dict[int, int] = {}  # worker → pid, from /readyz (each lands on either)
        for _ in range(TRIES):
            with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/readyz", timeout=WAIT) as r:
                ready = json.loads(r.read())
            pids[ready["worker"]] = ready["pid"]
            if len(pids) == 2:
                break
        assert len(set(pids.values())) == 2 and not port_free(srv.port), pids
        os.kill(srv.proc.pid, signal.SIGKILL)  # the supervisor alone, not its group
        assert srv.proc.wait(timeout=WAIT) == -signal.SIGKILL
        wait_until(lambda: not any(map(running, pids.values())), "workers exit", WAIT)
        wait_until(lambda: port_free(srv.port), f"port {srv.port} free", WAIT)
        assert "Traceback" not in srv.text(), srv.text()
    finally:
        srv.stop()


ORPHAN = """
import multiprocessing as mp
import sys
import time

from lipstream.server import workers


def child() -> None:
    parent = mp.parent_process()
    assert parent is not None
    workers.watch_parent(parent.sentinel, grace_s=float(sys.argv[1]))
    time.sleep(600)  # until the watch's SIGTERM (no handler: it ends the process)


if __name__ == "__main__":
    p = mp.get_context("spawn").Process(target=child)
    p.start()
    print(p.pid, flush=True)
    time.sleep(600)
"""


def test_the_parent_pipe_alone_stops_an_orphaned_worker(tmp_path: Path) -> None:
    """The portable half (no prctl): a spawned child that only watches its parent's pipe
    stops when the parent is SIGKILLed."""
    script = tmp_path / "orphan.py"
    script.write_text(ORPHAN)
    proc = spawn([sys.executable, str(script), str(WAIT)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        child = int(proc.stdout.readline())
        assert running(child)
        os.kill(proc.pid, signal.SIGKILL)
        wait_until(lambda: not running(child), "the orphan exits", WAIT)
    finally:
        stop(proc, signal.SIGKILL)
