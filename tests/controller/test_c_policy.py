"""The actor as generated C: strict build, parity with onnxruntime, int8 accuracy, in the loop.

Compiles with the machine's ``cc`` (skipped where there is none) against the shipped policy
``policies/rl_a.onnx`` (a trained 3x256 actor), on 10 k random states and 10 k states of a
drive: ``hudds`` driven by the same policy through the controller's own chain, the values
passing through the codec as the controller decodes them from the bus.
"""

from __future__ import annotations

import hashlib
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from policy_factory import write_policy

from controller import c_export
from controller.c_runtime import (
    SHARED_FLAGS,
    CActor,
    CPolicy,
    build_library,
    c_actions,
    compare_actions,
    onnxruntime_actions,
    random_states,
)
from controller.policy import OnnxPolicy, PolicyError

ROOT = Path(__file__).parents[2]
RL_A = ROOT / "policies" / "rl_a.onnx"
RL_B = ROOT / "policies" / "rl_b.onnx"
N_STATES = 10_000
REL_TOL = 1e-4
# int8 accuracy as reported in docs/deploy.md (measured: 4.4e-3 torque, 8 of 10 k gear commands
# on random states); the bounds leave room for other trained policies, not for a broken build.
INT8_TORQUE_ABS = 1e-2
INT8_GEAR_DISAGREE_FRAC = 3e-3

pytestmark = pytest.mark.skipif(
    shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler"
)


@pytest.fixture(scope="module")
def c_dirs(tmp_path_factory):
    out = {}
    for variant, int8 in (("float", False), ("int8", True)):
        d = tmp_path_factory.mktemp(f"c_{variant}")
        c_export.export_c(RL_A, d, int8=int8)
        out[variant] = d
    return out


@pytest.fixture(scope="module")
def libs(c_dirs):
    """Both variants built with the portable strict flags (-Werror: any warning fails)."""
    return {k: build_library(d, SHARED_FLAGS) for k, d in c_dirs.items()}


@pytest.fixture(scope="module")
def random_set():
    meta = OnnxPolicy(RL_A).metadata
    return random_states(
        N_STATES, np.asarray(meta["obs_mean"]), np.asarray(meta["obs_std"]), 10, seed=3
    )


class _Recording:
    """Wraps the onnxruntime policy and keeps every (obs, mask) the chain feeds it."""

    def __init__(self, policy: OnnxPolicy):
        self.p = policy
        self.obs: list[np.ndarray] = []
        self.mask: list[np.ndarray] = []

    def __getattr__(self, name):
        return getattr(self.p, name)

    def act_full(self, obs, mask):
        self.obs.append(np.array(obs[0], np.float32))
        self.mask.append(np.array(mask[0], np.float32))
        return self.p.act_full(obs, mask)


@pytest.fixture(scope="module")
def drive_set():
    from controller.pipeline import ControlPipeline
    from plant_sim.pipeline_eval import run_pipeline

    rec = _Recording(OnnxPolicy(RL_A))
    run_pipeline(ControlPipeline(rec), "hudds")
    assert len(rec.obs) >= N_STATES
    return np.stack(rec.obs[:N_STATES]), np.stack(rec.mask[:N_STATES])


def test_strict_build_and_header_carry_the_policy_identity(c_dirs, libs):
    sha = hashlib.sha256(RL_A.read_bytes()).hexdigest()
    meta = OnnxPolicy(RL_A).metadata
    for variant, d in c_dirs.items():
        hdr = (d / c_export.HEADER_NAME).read_text()
        assert c_export.header_sha256(d / c_export.HEADER_NAME) == sha
        assert f"#define ECOSHIFT_POLICY_GEAR_DECISION_STEPS {meta['gear_decision_steps']}" in hdr
        assert f"#define ECOSHIFT_POLICY_CONTROL_PERIOD_S {meta['control_period_s']!r}" in hdr
        for i, name in enumerate(meta["obs_names"]):
            assert f"obs[{i}] = {name}" in hdr
        assert CActor(libs[variant]).sha256 == sha
        src = (d / c_export.SOURCE_NAME).read_text()
        # only <math.h> and our header; no heap, no mutable file-scope state
        assert re.findall(r"#include\s+(\S+)", src) == ['"ecoshift_policy.h"', "<math.h>"]
        assert "malloc" not in src
        assert all(
            line.startswith(("static const", "const char", "int ", "static float"))
            for line in src.splitlines()
            if line and line[0].isalpha()
        )


def test_inner_loops_vectorise_at_o2(c_dirs):
    """The axpy layout: GCC vectorises every layer's inner loop at -O2 without -ffast-math."""
    cc = shutil.which("gcc")
    if cc is None:
        pytest.skip("vectorisation report needs gcc")
    res = subprocess.run(
        [cc, *c_export.CFLAGS_CHECK, "-fopt-info-vec-optimized", "-c", "-o", "/dev/null",
         str(c_dirs["float"] / c_export.SOURCE_NAME)],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert res.stderr.count("loop vectorized") >= 4, res.stderr  # 3 trunk layers + fused head


def test_float_c_matches_onnxruntime_on_random_states(libs, random_set):
    obs, mask = random_set
    acc = compare_actions(onnxruntime_actions(RL_A, obs, mask), c_actions(libs["float"], obs, mask))
    assert acc["states"] == N_STATES
    assert acc["torque_mean/max_rel_diff"] <= REL_TOL, acc
    assert acc["gear_cmd/disagreements_clear"] == 0, acc
    assert acc["gear_cmd/clear_states"] > 0.9 * N_STATES


@pytest.mark.slow
def test_float_c_matches_onnxruntime_on_a_drive(libs, drive_set):
    obs, mask = drive_set
    assert np.ptp(obs[:, 0]) > 10.0 and len(np.unique(obs[:, 3])) >= 5  # a real drive
    acc = compare_actions(onnxruntime_actions(RL_A, obs, mask), c_actions(libs["float"], obs, mask))
    assert acc["torque_mean/max_rel_diff"] <= REL_TOL, acc
    assert acc["gear_cmd/disagreements_clear"] == 0, acc


@pytest.mark.slow
def test_int8_c_meets_its_reported_accuracy(libs, random_set, drive_set, c_dirs):
    for obs, mask in (random_set, drive_set):
        acc = compare_actions(
            onnxruntime_actions(RL_A, obs, mask), c_actions(libs["int8"], obs, mask)
        )
        assert acc["torque_mean/max_abs_diff"] <= INT8_TORQUE_ABS, acc
        assert acc["gear_cmd/disagreements"] <= INT8_GEAR_DISAGREE_FRAC * len(obs), acc
        assert acc["torque_mean/max_abs_diff"] > 0  # it is a different (quantised) function
    a = c_export.read_actor(RL_A)
    assert c_export.weight_bytes(a, True) < 0.3 * c_export.weight_bytes(a, False)


def test_cpolicy_acts_like_the_onnxruntime_policy(libs):
    c, ref = CPolicy(RL_A, library=libs["float"]), OnnxPolicy(RL_A)
    assert c.policy_id == ref.policy_id and c.runtime == "c"
    obs = np.array([[12.0, 0.3, 0.5, 6.0]])
    mask = np.array([[True, True, True]])
    a, b = c.act_full(obs, mask), ref.act_full(obs, mask)
    assert a.gear_cmd[0] == b.gear_cmd[0]
    for f in ("torque_mean", "torque_std", "wheel_torque_nm", "log_prob", "gear_probs"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-4, atol=1e-4)
    # batch and exploring paths go through the same C outputs
    obs4, mask4 = np.repeat(obs, 4, 0), np.repeat(mask, 4, 0)
    np.testing.assert_allclose(c.act_full(obs4, mask4).torque_mean, b.torque_mean[0], rtol=1e-4)


def test_non_finite_input_gives_nan_for_the_supervisor(libs):
    c = CPolicy(RL_A, library=libs["float"])
    a = c.act_full(np.array([[np.nan, 0.0, 0.0, 5.0]]), np.ones((1, 3), bool))
    assert np.isnan(a.wheel_torque_nm[0]) and a.gear_cmd[0] == 0


def test_library_of_another_policy_is_refused(tmp_path):
    d = tmp_path / "b"
    c_export.export_c(RL_B, d)
    lib_b = build_library(d)
    with pytest.raises(PolicyError, match=r"not .*rl_a\.onnx"):
        CPolicy(RL_A, library=lib_b)
    with pytest.raises(PolicyError, match="ECOSHIFT_POLICY_SHA256"):
        CPolicy(RL_A, source_dir=d)


def test_a_graph_that_is_not_the_actor_is_refused(tmp_path):
    p = write_policy(tmp_path / "tiny.onnx")  # a valid policy file, but one layer, no trunk
    with pytest.raises(c_export.CExportError, match=r"tiny\.onnx: not the ecoshift actor graph"):
        c_export.export_c(p, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_cli_exports_without_torch_and_fails_in_one_line(tmp_path):
    code = (
        "import sys; sys.modules['torch'] = None\n"  # importing torch would raise
        "from ecoshift.cli import main\n"
        f"sys.exit(main(['export', '--c', {str(tmp_path / 'c')!r}, '--policy', {str(RL_A)!r},"
        " '--int8', '--check-states', '200']))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert "int8 (per-channel)" in r.stdout and "warning-free" in r.stdout
    assert (tmp_path / "c" / "ecoshift_policy.c").is_file()
    r = subprocess.run(
        [sys.executable, "-m", "ecoshift.cli", "export", "--c", str(tmp_path / "x"), "--policy",
         str(tmp_path / "missing.onnx")],
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "missing.onnx" in r.stderr
