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


# Files by their cost on 2 cores (``--durations``), dearest first, alternating the ones that
# start hubs and processes with in-process ones. ``-n 2 --dist loadfile`` hands whole files to
# the two workers in collection order; xdist's own default order (most tests first) started
# the few-test, minute-long files last and left one worker idle for minutes at the end.
HEAVY_FIRST = (
    "integration/test_closed_loop_faults.py",
    "training/test_train_loop.py",
    "integration/test_closed_loop.py",
    "plant_sim/test_baseline_runs.py",
    "integration/test_fault_matrix.py",
    "scale/test_scale_ray.py",
    "integration/test_closed_loop_logging.py",
    "plant_sim/test_pipeline_eval.py",
    "integration/test_auth_bus.py",
    "training/test_report.py",
    "training/test_offline.py",
    "controller/test_c_policy.py",
    "plant_sim/test_can_node.py",
    "integration/test_c_runtime_loop.py",
    "controller/test_controller_fuzz.py",
)


def pytest_configure(config) -> None:
    if hasattr(config.option, "loadscopereorder"):  # pytest-xdist: keep the order below
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items) -> None:
    """Dearest files first (``HEAVY_FIRST``), the rest in their usual order."""
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}

    def key(item) -> int:
        rel = item.nodeid.split("::", 1)[0].removeprefix("tests/")
        return rank.get(rel, len(rank))

    items.sort(key=key)  # stable: tests inside a file keep their order
