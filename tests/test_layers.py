"""The layers show in the imports: what a client command loads, and (import-linter) what
may import what."""

from __future__ import annotations

import subprocess
import sys

from harness import deadline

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
