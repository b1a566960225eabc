"""core/ stays pure: no asyncio, sockets, environment, metrics, codecs or WebRTC."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import lipstream.core

ROOT = Path(__file__).resolve().parents[2]
#: What the core may not import: the libraries of import-linter's "core" contract
#: (pyproject.toml; tests/test_layers.py checks the whole import graph), here named with
#: the file of each import. Codecs and WebRTC are I/O-layer concerns (server/opus.py,
#: server/whip.py): the core takes coded audio through an injected decoder and the
#: session sees PCM.
FORBIDDEN = {
    m
    for c in tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"][
        "contracts"
    ]
    if c["id"] == "core"
    for m in c["forbidden_modules"]
}


def test_core_imports_are_pure() -> None:
    assert {"asyncio", "websockets", "os", "av"} <= FORBIDDEN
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
