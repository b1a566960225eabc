"""The layers show in the imports: what may import what (import-linter's contracts), and
what a client command loads."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

from setuptools import find_packages

from harness import deadline

ROOT = Path(__file__).resolve().parents[1]

#: What ``lipstream stream``, ``subscribe``, ``token``, ``healthcheck``, ``vmc`` and the
#: Python clients load: the parser of every command and the clients, none of the engine
#: (its compiled stages cost seconds of start-up that a client has no use for).
CLIENT_SIDE = ("lipstream.client", "lipstream.whip_client", "lipstream.vmc")


def test_the_commands_and_the_clients_load_no_engine() -> None:
    code = (
        "import sys, importlib\n"
        "import lipstream.cli\n"
        "lipstream.cli.build_parser()\n"
        f"for m in {CLIENT_SIDE!r}: importlib.import_module(m)\n"
        "loaded = sorted(m for m in sys.modules if m in ('numba', 'lipstream.core.kernels',"
        " 'lipstream.core.session', 'lipstream.server.app'))\n"
        "assert not loaded, loaded\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=deadline(60),
        check=False,
    )
    assert r.returncode == 0, r.stderr


def test_the_import_contracts_hold() -> None:
    """import-linter's contracts (pyproject.toml, ``[tool.importlinter]``) on this
    checkout's code: bench → training → lipstream; inside the package the parser, the
    commands, the file path and the clients, then the core; the core pure; no circles."""
    path = os.pathsep.join([str(ROOT / "service"), str(ROOT), os.environ.get("PYTHONPATH", "")])
    r = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys; from importlinter.cli import lint_imports_command as c; sys.exit(c())",
            "--no-cache",  # nothing written into the checkout
            "--no-logo",
        ],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": path},
        capture_output=True,
        text=True,
        timeout=deadline(120),
        check=False,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(r"Contracts: [1-9]\d* kept, 0 broken", r.stdout), r.stdout


def test_the_package_ships_neither_training_nor_bench() -> None:
    """What setuptools packages (pyproject.toml's packages.find) is lipstream alone."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    where = project["tool"]["setuptools"]["packages"]["find"]["where"]
    shipped = {p for w in where for p in find_packages(str(ROOT / w))}
    assert "lipstream.core" in shipped
    assert {p.split(".")[0] for p in shipped} == {"lipstream"}, sorted(shipped)
