"""Shared by the Ray tests: skip them with a clear reason where ray is not installed."""

from __future__ import annotations

import importlib.util

import pytest

HAVE_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(
    not HAVE_RAY, reason="ray is not installed: pip install -e '.[scale]' (the CI command does)"
)
