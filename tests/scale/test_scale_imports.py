"""The plain CLI, the controller and every serial command run without importing Ray."""

from __future__ import annotations

import os
import subprocess
import sys

from scale_helpers import needs_ray

PLAIN = (
    "ecoshift.cli",
    "controller.run",
    "plant_sim.evaluate",
    "training.train",
    "training.collect",
    "canlog.cli",
    "ecoshift.scale.sweep",
    "ecoshift.scale.evaluate",
    "canlog.ray_decode",
)


def _modules_after(code: str) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", code + "\nimport sys; print(' '.join(sorted(sys.modules)))"],
        capture_output=True, text=True, check=True, env=dict(os.environ), timeout=120,
    )  # fmt: skip
    return set(out.stdout.split())


def test_imports_and_help_leave_ray_out():
    code = "\n".join(f"import {m}" for m in PLAIN)
    code += (
        "\nimport contextlib, io\nfrom ecoshift.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    assert main(['--help']) == 0\n"
        "    for cmd in ('sweep', 'evaluate', 'decode', 'collect'):\n"
        "        try:\n"
        "            main([cmd, '--help'])\n"
        "        except SystemExit:\n"
        "            pass\n"
    )
    mods = _modules_after(code)
    assert "plant_sim.evaluate" in mods and "ecoshift.scale.sweep" in mods
    assert not {m for m in mods if m == "ray" or m.startswith("ray.")}


@needs_ray
def test_ray_is_imported_by_the_ray_path_only():
    mods = _modules_after("from ecoshift.scale.runtime import import_ray\nimport_ray()")
    assert "ray" in mods
