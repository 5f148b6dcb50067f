"""A newcomer's first hour (issue 17): shipped policies found from any directory, demo that
stops at once when a node fails, a controller that does not wait for ever, the evaluate table's
% against the baseline. Real processes on a real hub; short cycles."""

from __future__ import annotations

import re
import subprocess
import time
from pathlib import Path

import pytest
from closed_loop_helpers import cli, write_short_cycle

from controller.policy import SHIPPED_POLICIES, resolve_policy_path, shipped_policy_dir
from plant_sim.closed_loop import DemoError, run_closed_loop

ROOT = Path(__file__).parents[2]


def test_shipped_policies_are_package_data_of_controller():
    """The wheel carries policies/ as controller/policies (a symlink in the checkout): every
    shipped file and its manifest match the package-data globs of pyproject.toml."""
    text = (ROOT / "pyproject.toml").read_text()  # (tomllib is 3.11+; we support 3.10)
    block = text.split("[tool.setuptools.package-data]", 1)[1].split("\n[", 1)[0]
    entry = re.search(r"^controller = \[(.*?)\]", block, flags=re.S | re.M)
    globs = re.findall(r'"([^"]+)"', entry.group(1))
    packaged = {p.name for g in globs for p in (ROOT / "controller").glob(g)}
    for name in SHIPPED_POLICIES:
        assert {f"{name}.onnx", f"{name}.manifest.json"} <= packaged, name
    assert (ROOT / "controller" / "policies").resolve() == (ROOT / "policies").resolve()


def test_one_rule_finds_shipped_policies_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    want = (shipped_policy_dir() / "rl_a.onnx").resolve()
    for spec in ("rl_a", "rl_a.onnx", "policies/rl_a.onnx"):
        assert resolve_policy_path(spec).resolve() == want, spec
    mine = tmp_path / "policies" / "rl_a.onnx"  # a user's own file of the same name wins
    mine.parent.mkdir()
    mine.write_bytes(b"mine")
    assert resolve_policy_path("policies/rl_a.onnx") == Path("policies/rl_a.onnx")
    assert resolve_policy_path("elsewhere/rl_a.onnx") == Path("elsewhere/rl_a.onnx")
    assert resolve_policy_path("nosuch.onnx") == Path("nosuch.onnx")


def test_report_and_evaluate_outside_the_checkout_use_the_shipped_policies(tmp_path):
    """Run from a directory with no policies/: report still has RL A and RL B, evaluate finds
    policies/rl_a.onnx and prints the % against the baseline."""
    cycle = write_short_cycle(tmp_path / "short.csv")
    rep = subprocess.run(
        cli("report", "--out", "rep", "--cycle", str(cycle), "--no-dp", "--no-progress"),
        capture_output=True, text=True, cwd=tmp_path, timeout=300,
    )  # fmt: skip
    assert rep.returncode == 0, rep.stderr
    assert "leaving out" not in rep.stderr
    assert " RL A " in rep.stdout and " RL B " in rep.stdout
    ev = subprocess.run(
        cli("evaluate", "--controller", "policies/rl_a.onnx", "--cycle", str(cycle)),
        capture_output=True, text=True, cwd=tmp_path, timeout=300,
    )  # fmt: skip
    assert ev.returncode == 0, ev.stderr
    header, _, row = ev.stdout.splitlines()[1:4]
    assert "vs base" in header
    gain = float(row.split()[2].rstrip("%"))
    mpg_policy = float(row.split()[1])
    base = subprocess.run(
        cli("evaluate", "--controller", "baseline", "--cycle", str(cycle)),
        capture_output=True, text=True, cwd=tmp_path, timeout=300,
    )  # fmt: skip
    base_header, _, base_row = base.stdout.splitlines()[1:4]
    assert "vs base" not in base_header  # the baseline against itself says nothing
    mpg_base = float(base_row.split()[1])
    assert gain == pytest.approx(100 * (mpg_policy / mpg_base - 1), abs=0.2)


def test_a_failing_node_ends_the_closed_loop_at_once(hub_url, tmp_path):
    """The plant refuses its cycle while the controller waits for a plant: demo used to hang
    30 s in the controller's wait and end in subprocess.TimeoutExpired."""
    t0 = time.monotonic()
    with pytest.raises(DemoError, match="the plant exited with code 2"):
        run_closed_loop("remote", hub_url, "baseline", str(tmp_path / "nosuch.csv"), tmp_path)
    assert time.monotonic() - t0 < 25


def test_controller_idle_exit_counts_from_start_up(hub_url):
    """No plant ever comes: --idle-exit 1 ends the controller (exit 1, with a message) instead
    of waiting for ever."""
    r = subprocess.run(
        cli("controller", "-i", "remote", "-c", hub_url, "--policy", "baseline",
            "--idle-exit", "1"),
        capture_output=True, text=True, timeout=90,
    )  # fmt: skip
    assert r.returncode == 1, r.stdout + r.stderr
    assert "no frame in 1 s since start-up" in r.stderr and "Traceback" not in r.stderr


def test_demo_checks_its_inputs_before_starting_any_node(tmp_path):
    """A bad cycle is one line and exit 2 within a process start-up, not 30 s and a traceback."""
    bad = tmp_path / "wrongcols.csv"
    bad.write_text("t,v\n0,0\n1,1\n")
    t0 = time.monotonic()
    r = subprocess.run(
        cli("demo", "--cycle", str(bad)), capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        f"ecoshift demo: {bad}: line 1: expected header time_s,speed_mps or time_s,speed_kph or "
        "time_s,speed_mph, got ['t', 'v']"
    ]
    assert "started a CAN hub" not in r.stdout  # nothing was started
    assert time.monotonic() - t0 < 60
