"""Two workers, one Redis: a publisher on one worker, a subscriber on the other.

``lipstream serve --workers 2 --broker redis://127.0.0.1:PORT`` with a real
``redis-server`` started here. ``tests/server/test_redis.py`` already runs two workers
with several subscribers, but the kernel picks the worker for each connection, so it
cannot tell whether any subscriber sat on the other worker. Here each connection's
worker is looked up, and the test connects again until the publisher and the
subscriber are on different workers; then the subscriber must get every frame.

The server does not say which worker a connection reached (neither ``started``,
``subscribed`` nor ``/readyz`` carries a worker id), so the test asks Linux: the
server-side socket of a loopback connection is the ``/proc/net/tcp`` entry whose
remote port is the client's local port, and its inode is open in exactly one worker's
``/proc/PID/fd``.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
from pathlib import Path

from deployutil import WAIT, Server, base_env, redis_server, tone
from websockets.sync.client import ClientConnection, connect

from lipstream.server.workers import KILL_MARGIN_S

#: Connections tried to land on a given worker; each lands on a worker at random, so
#: missing one worker 40 times in a row has probability 2**-40.
TRIES = 40


def children(pid: int) -> set[int]:
    out = set()
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            # pid (comm) state ppid ...; comm may contain spaces, so split after ')'.
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.add(int(entry))
    return out


def server_side_inode(server_port: int, client_port: int) -> int:
    """Inode of the accepted socket 127.0.0.1:server_port <-> 127.0.0.1:client_port."""
    local = f"0100007F:{server_port:04X}"
    remote = f"0100007F:{client_port:04X}"
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        f = line.split()
        if f[1] == local and f[2] == remote:
            return int(f[9])
    raise AssertionError(f"no server socket for client port {client_port} in /proc/net/tcp")


def worker_of(ws: ClientConnection, server_port: int, workers: set[int]) -> int:
    inode = server_side_inode(server_port, ws.socket.getsockname()[1])
    owners = set()
    for pid in workers:
        fd_dir = Path(f"/proc/{pid}/fd")
        for fd in os.listdir(fd_dir):
            try:
                if os.readlink(fd_dir / fd) == f"socket:[{inode}]":
                    owners.add(pid)
            except OSError:
                continue
    assert len(owners) == 1, f"socket {inode} owned by {owners} of workers {workers}"
    return owners.pop()


def open_on(
    url: str, port: int, workers: set[int], want: set[int]
) -> tuple[contextlib.ExitStack, ClientConnection, int]:
    """Connect until the connection lands on a worker in ``want``; the stack closes it."""
    for _ in range(TRIES):
        stack = contextlib.ExitStack()
        ws = stack.enter_context(connect(url, open_timeout=WAIT))
        pid = worker_of(ws, port, workers)
        if pid in want:
            return stack, ws, pid
        stack.close()
    raise AssertionError(f"{TRIES} connections never reached workers {want}")


def publish(ws: ClientConnection, audio: bytes) -> tuple[str, list[dict[str, object]]]:
    """One whole session on ``ws``: (session id, its mouth messages)."""
    ws.send(json.dumps({"type": "start", "v": 1, "sample_rate": 16000, "format": "json"}))
    started = json.loads(ws.recv(timeout=WAIT))
    assert started["type"] == "started", started
    ws.send(audio)
    ws.send(json.dumps({"type": "end"}))
    frames: list[dict[str, object]] = []
    for _ in range(10_000):  # bounded
        m = json.loads(ws.recv(timeout=WAIT))
        if m["type"] == "ended":
            return started["session"], frames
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
        workers = children(srv.proc.pid)
        assert len(workers) >= 2, workers  # the two workers (spawn may add a helper)
        url = f"ws://127.0.0.1:{srv.port}"

        sub_cm, sub, sub_pid = open_on(
            f"{url}/v1/subscribe?room=w&format=json", srv.port, workers, workers
        )
        assert json.loads(sub.recv(timeout=WAIT))["type"] == "subscribed"
        others = workers - {sub_pid}
        pub_cm, pub, pub_pid = open_on(f"{url}/v1/publish?room=w", srv.port, workers, others)
        assert pub_pid != sub_pid
        with sub_cm, pub_cm:
            session, frames = publish(pub, tone(1.0))
            got = received(sub, session)
        assert got[0]["type"] == "started"
        assert got[-1]["type"] == "ended"
        relayed = [m for m in got if m["type"] == "mouth"]
        assert len(frames) == 24 and relayed == frames

        srv.proc.send_signal(signal.SIGTERM)
        assert srv.proc.wait(timeout=10.0 + 2 * KILL_MARGIN_S) == 0
        assert "Traceback" not in srv.text(), srv.text()
    finally:
        if srv is not None:
            srv.stop()
        redis.kill()
        redis.wait()
