"""Fixtures for the service tests; helpers live in ``srvutil``."""

from __future__ import annotations

import sys
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from srvutil import make_config

from lipstream.server.app import App, running


@pytest.fixture
async def app() -> AsyncIterator[App]:
    async with running(make_config()) as a:
        yield a
