"""Shared fixtures: a real python-can-remote hub in its own process, as CI and users run it."""

from __future__ import annotations

import pytest
from hub_process import start_hub_process, stop_process


@pytest.fixture
def hub_url():
    """A fresh hub per test (isolated virtual bus)."""
    proc, url = start_hub_process()
    try:
        yield url
    finally:
        stop_process(proc)
