"""A local Ray with 2 CPUs on 127.0.0.1 (no dashboard), started once for all Ray tests."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def ray_local():
    """Ray started once per session: 2 CPUs, loopback only, no dashboard."""
    from ecoshift.scale.runtime import import_ray, start_local

    ray = import_ray()
    if not ray.is_initialized():
        start_local(ray, num_cpus=2)
    yield ray
    ray.shutdown()
