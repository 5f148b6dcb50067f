"""The controller's vehicle knowledge is numpy only: no torch, no numba, no plant_sim."""

from __future__ import annotations

import subprocess
import sys

MODULES = (
    "controller.vehicle_spec",
    "controller.drivetrain",
    "controller.engine_map",
    "controller.pedals",
    "controller.actuation",
    "controller.baseline",
    "controller.policy_api",
)


def test_imports_stay_lean():
    code = (
        "import sys\n"
        + "".join(f"import {m}\n" for m in MODULES)
        + "import controller.engine_map as e; e.load_engine_map()\n"
        + "bad = [m for m in ('torch', 'numba', 'plant_sim', 'training', 'scipy') "
        + "if m in sys.modules]\n"
        + "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", out.stdout
