"""Golden files: the exact bytes of every format for one small analysis.

The files in ``golden/`` change only on purpose.  After a deliberate change to a
writer or a mapping table, regenerate them and review the diff::

    LIPSTREAM_REGEN_GOLDEN=1 pytest tests/core/export/test_export_golden.py

Without the variable a difference fails the test.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest

from lipstream.core.export import EXTENSIONS, FORMATS, render

GOLDEN = Path(__file__).with_name("golden")
REGEN_ENV = "LIPSTREAM_REGEN_GOLDEN"
SOUND_FILE = "/audio/hello.wav"


@pytest.mark.parametrize("fmt", FORMATS)
def test_golden(fmt: str, make: Any) -> None:
    text, _ = render(make(n=24, fps=24, seed=7), fmt, SOUND_FILE)
    path = GOLDEN / f"{fmt}.{EXTENSIONS[fmt]}"
    if os.environ.get(REGEN_ENV) == "1":
        GOLDEN.mkdir(exist_ok=True)
        path.write_bytes(text.encode("utf-8"))
    assert path.read_bytes() == text.encode("utf-8"), f"{path} differs; see {REGEN_ENV}"


def test_golden_moho_preston_blair(make: Any) -> None:
    text, _ = render(make(n=24, fps=24, seed=7), "moho", SOUND_FILE, preston_blair=True)
    path = GOLDEN / "moho-preston-blair.dat"
    if os.environ.get(REGEN_ENV) == "1":
        path.write_bytes(text.encode("utf-8"))
    assert path.read_bytes() == text.encode("utf-8"), f"{path} differs; see {REGEN_ENV}"
