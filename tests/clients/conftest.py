"""Fixtures for the client tests; helpers live in ``clientutil``."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from clientutil import serve


@pytest.fixture(scope="module")
def server_url() -> Iterator[str]:
    """``ws://127.0.0.1:PORT`` of a ``lipstream serve --port 0`` child process."""
    with serve() as url:
        yield url
