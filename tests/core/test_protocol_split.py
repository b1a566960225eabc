"""The protocol package: its engine-free parts load without the engine, and the package
re-exports every public name of its modules."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

import lipstream.core.protocol as protocol
from harness import deadline
from lipstream.core import settings

#: Every module of the package but the session factory's: none of them may load numba.
ENGINE_FREE = (
    "lipstream.core.protocol",
    "lipstream.core.protocol.errors",
    "lipstream.core.protocol.limits",
    "lipstream.core.protocol.messages",
    "lipstream.core.protocol.codec",
    "lipstream.core.protocol.publisher",
)


@pytest.mark.parametrize("module", ENGINE_FREE)
def test_engine_free_modules_import_without_numba(module: str) -> None:
    # A fresh interpreter: this one has long since loaded the engine.
    code = (
        f"import sys, {module}\n"
        "assert 'lipstream.core.kernels' not in sys.modules, 'the engine was imported'\n"
        "assert 'numba' not in sys.modules, 'numba was imported'\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=deadline(60),
        check=False,
    )
    assert r.returncode == 0, r.stderr


def test_decoding_and_the_state_machine_run_without_numba() -> None:
    """Not only importing: decoding a start and refusing bad audio stay engine-free."""
    code = (
        "import sys\n"
        "from lipstream.core.protocol import PublishProtocol, decode_client, decode_server\n"
        'decode_client(\'{"type":"start","v":1,"sample_rate":16000}\')\n'
        'decode_server(\'{"type":"ended","session":"s","frames":0,"samples":0}\')\n'
        "p = PublishProtocol('s')\n"
        "assert p.receive(b'\\x00\\x00')[0].code.value == 'bad_state'\n"
        "assert 'numba' not in sys.modules, 'numba was imported'\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=deadline(60),
        check=False,
    )
    assert r.returncode == 0, r.stderr


def _defined(module: str) -> list[str]:
    """Public names a module defines at its top level (not those it imports)."""
    path = importlib.import_module(module).__file__
    assert path is not None
    tree = ast.parse(Path(path).read_text(encoding="utf-8"))
    names: list[str] = []
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.ClassDef):
            names.append(node.name)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.append(node.target.id)
        elif isinstance(node, ast.Assign):
            names += [t.id for t in node.targets if isinstance(t, ast.Name)]
    return [n for n in names if not n.startswith("_")]


def test_the_package_re_exports_every_public_name_of_its_modules() -> None:
    modules = (*ENGINE_FREE[1:], "lipstream.core.protocol.session_factory")
    defined = {n: m for m in modules for n in _defined(m)}
    assert "PublishProtocol" in defined and "decode_client" in defined
    borrowed = {"ENCODINGS", "SAMPLE_WIDTH"}  # the engine's, from lipstream.core.pcm
    # the stream settings' own, from lipstream.core.settings (one type for every door)
    from_settings = {
        "DEFAULT_OUTPUTS",
        "OUTPUTS",
        "TUNING_FIELDS",
        "StreamSettings",
        "TuningValue",
        "parse_tuning_value",
    }
    assert sorted(defined) == sorted(set(protocol.__all__) - borrowed - from_settings)
    for name in from_settings:
        assert getattr(protocol, name) is getattr(settings, name), name
    for name, module in defined.items():
        assert getattr(protocol, name) is getattr(importlib.import_module(module), name)
