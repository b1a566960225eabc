"""Helpers for the deployment tests: repo paths, Dockerfile parsing, server subprocesses.

Docker cannot run on the test machine, so the Dockerfile is read as data
(``dockerfile-parse``) and its commands are run here, with its ``ENV``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from dockerfile_parse import DockerfileParser

from harness import START, WAIT, spawn, stop, wait_until

ROOT = Path(__file__).resolve().parents[2]
#: Where the image's NUMBA_CACHE_DIR (``/tmp/numba-cache``, the container's writable
#: tmpfs) points when the tests run the image's commands here: inside the clone and
#: ignored by git, so that the tests leave nothing in the machine's /tmp (and later runs
#: load the kernels from it instead of compiling them again).
NUMBA_CACHE = ROOT / ".numba-cache"
DEPLOY = ROOT / "deploy"
K8S = DEPLOY / "k8s"

# --- Dockerfile ------------------------------------------------------------------------


@dataclass
class Stage:
    base: str
    name: str | None
    instructions: list[tuple[str, str]] = field(default_factory=list)

    def all(self, instruction: str) -> list[str]:
        return [v for i, v in self.instructions if i == instruction]

    def last(self, instruction: str) -> str:
        found = self.all(instruction)
        assert found, f"no {instruction} in the final stage of the Dockerfile"
        return found[-1]


@dataclass
class Dockerfile:
    stages: list[Stage]
    env: dict[str, str]  #: the final stage's ENV, as the container sees it

    @property
    def final(self) -> Stage:
        return self.stages[-1]

    def exec_form(self, instruction: str) -> list[str]:
        """ENTRYPOINT / CMD of the final stage; they must be in exec (JSON) form."""
        raw = self.final.last(instruction)
        assert raw.lstrip().startswith("["), f"{instruction} is in shell form: {raw!r}"
        argv = json.loads(raw)
        assert isinstance(argv, list) and all(isinstance(a, str) for a in argv), argv
        return argv

    def healthcheck(self) -> tuple[dict[str, str], list[str]]:
        """(options, argv) of HEALTHCHECK; shell form becomes ``/bin/sh -c CMD`` as in Docker."""
        raw = self.final.last("HEALTHCHECK")
        m = re.fullmatch(r"\s*((?:--[a-z-]+=\S+\s+)*)CMD\s+(.+)", raw, re.S)
        assert m, f"HEALTHCHECK not of the form [OPTIONS] CMD command: {raw!r}"
        opts = dict(o[2:].split("=", 1) for o in m.group(1).split())
        cmd = m.group(2).strip()
        argv = json.loads(cmd) if cmd.startswith("[") else ["/bin/sh", "-c", cmd]
        return opts, argv


def dockerfile() -> Dockerfile:
    parser = DockerfileParser(str(ROOT / "Dockerfile"))
    stages: list[Stage] = []
    for item in parser.structure:
        ins, value = item["instruction"], item["value"]
        if ins == "FROM":
            parts = value.split()
            name = parts[2] if len(parts) == 3 and parts[1].upper() == "AS" else None
            stages.append(Stage(parts[0], name))
        elif stages and ins != "COMMENT":
            stages[-1].instructions.append((ins, value))
    assert stages, "Dockerfile has no FROM"
    return Dockerfile(stages, dict(parser.envs))


def dockerignore_excludes(path: str) -> bool:
    """Whether ``.dockerignore`` keeps ``path`` (relative, posix) out of the build context.

    Docker's rules: patterns are matched in order and the last match wins; ``!`` re-includes;
    ``*`` does not cross ``/`` but ``**`` does; a pattern matching a parent directory
    matches everything under it.
    """
    lines = (ROOT / ".dockerignore").read_text().splitlines()
    patterns = [ln.strip() for ln in lines if ln.strip() and not ln.lstrip().startswith("#")]

    def regex(pat: str) -> re.Pattern[str]:
        out = ""
        for tok in re.split(r"(\*\*/?|\*|\?)", pat.strip("/")):
            out += {"**/": "(?:.*/)?", "**": ".*", "*": "[^/]*", "?": "[^/]"}.get(
                tok, re.escape(tok)
            )
        return re.compile(out)

    parts = path.strip("/").split("/")
    candidates = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    excluded = False
    for pat in patterns:
        negate = pat.startswith("!")
        rx = regex(pat[1:] if negate else pat)
        if any(rx.fullmatch(c) for c in candidates):
            excluded = not negate
    return excluded


# --- YAML manifests --------------------------------------------------------------------


def load_yaml(path: Path) -> Any:
    with path.open() as fh:
        return yaml.safe_load(fh)


def k8s_docs() -> list[tuple[Path, dict[str, Any]]]:
    out: list[tuple[Path, dict[str, Any]]] = []
    for path in sorted(K8S.glob("*.yaml")):
        with path.open() as fh:
            out.extend((path, d) for d in yaml.safe_load_all(fh) if d is not None)
    return out


def k8s_object(kind: str, name: str) -> dict[str, Any]:
    found = [d for _, d in k8s_docs() if d["kind"] == kind and d["metadata"]["name"] == name]
    assert len(found) == 1, f"expected one {kind}/{name} in deploy/k8s, found {len(found)}"
    return found[0]


# --- processes -------------------------------------------------------------------------


def script(name: str) -> str:
    """A console script of this interpreter's environment (the image's venv here)."""
    near = Path(sys.executable).parent / name
    if near.exists():
        return str(near)
    found = shutil.which(name)
    assert found, f"{name!r} is not installed (pip install -e . puts it next to python)"
    return found


def resolve(argv: list[str]) -> list[str]:
    """argv as the image runs it: its first word looked up on PATH, as exec does."""
    return [script(argv[0]) if "/" not in argv[0] else argv[0], *argv[1:]]


def base_env() -> dict[str, str]:
    """This machine's environment without any LIPSTREAM_ settings (a clean container)."""
    return {k: v for k, v in os.environ.items() if not k.startswith("LIPSTREAM_")}


def image_env(df: Dockerfile) -> dict[str, str]:
    """The Dockerfile's ENV minus PATH (the image's venv is this interpreter's env here),
    with NUMBA_CACHE_DIR moved into the clone (:data:`NUMBA_CACHE`)."""
    env = {k: v for k, v in df.env.items() if k != "PATH"}
    if "NUMBA_CACHE_DIR" in env:
        env["NUMBA_CACHE_DIR"] = str(NUMBA_CACHE)
    return env


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """A server subprocess in its own process group, its output to a file; waits for
    ``listening`` "listening on" lines (one per worker)."""

    def __init__(self, argv: list[str], env: dict[str, str], log: Path, *, listening: int = 1):
        self.log = log
        self._fh = log.open("wb")
        self.proc = spawn(argv, env=env, stdout=self._fh, stderr=subprocess.STDOUT)
        self.port = 0
        deadline = time.monotonic() + START
        while True:
            text = self.text()
            ports = re.findall(r"listening on http://[^ ]+:(\d+)", text)
            if len(ports) >= listening:
                self.port = int(ports[0])
                return
            if self.proc.poll() is not None:
                self.stop()
                pytest.fail(f"server exited with {self.proc.returncode} before listening:\n{text}")
            if time.monotonic() > deadline:
                self.stop()
                pytest.fail(f"server did not start listening within {START} s:\n{text}")
            time.sleep(0.05)

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def stop(self) -> None:
        """Stop the server's whole process group (its workers too); safe to call twice."""
        stop(self.proc, signal.SIGKILL)
        self._fh.close()


def redis_server(tmp: Path) -> tuple[subprocess.Popen[bytes], int]:
    """A real redis-server on a free loopback port (fails, never skips, if it is missing)."""
    exe = shutil.which("redis-server")
    if exe is None:
        pytest.fail("redis-server is not installed (Debian package redis-server); needed here")
    port = free_port()
    proc = spawn(
        [
            exe,
            "--port",
            str(port),
            "--bind",
            "127.0.0.1",
            "--dir",
            str(tmp),
            "--save",
            "",
            "--appendonly",
            "no",
        ],
        stdout=subprocess.DEVNULL,
    )

    def pong() -> bool:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=WAIT) as s:
                s.sendall(b"PING\r\n")
                return s.recv(16).startswith(b"+PONG")
        except OSError:
            return False

    try:
        wait_until(pong, "redis-server answering PING")
    except AssertionError:
        stop(proc, signal.SIGKILL)
        raise
    return proc, port


def tone(seconds: float, sr: int = 16000) -> bytes:
    """A gated two-partial voiced signal, int16 little-endian."""
    t = np.arange(int(sr * seconds)) / sr
    gate = np.sin(2 * np.pi * 3.0 * t) > -0.2
    x = gate * (0.4 * np.sin(2 * np.pi * 150 * t) + 0.3 * np.sin(2 * np.pi * 650 * t))
    return (x * 20000).astype("<i2").tobytes()
