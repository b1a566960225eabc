"""core/ stays pure: no asyncio, sockets, environment, metrics, codecs or WebRTC."""

from __future__ import annotations

import ast
from pathlib import Path

import lipstream.core

FORBIDDEN = {
    "asyncio",
    "websockets",
    "prometheus_client",
    "redis",
    "socket",
    "os",
    "threading",
    "jwt",
    # codecs and WebRTC are I/O-layer concerns (server/opus.py, server/whip.py): the
    # core takes coded audio through an injected decoder and the session sees PCM
    "av",
    "aiortc",
    "aioice",
}


def test_core_imports_are_pure() -> None:
    root = Path(lipstream.core.__file__).parent
    bad = []
    for path in root.rglob("*.py"):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            bad += [f"{path.name}: {n}" for n in names if n.split(".")[0] in FORBIDDEN]
    assert not bad, bad
