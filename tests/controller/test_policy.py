"""Policy files: verification before use, refusal with a clear reason, and inference."""

from __future__ import annotations

import json

import numpy as np
import pytest
from policy_factory import actor_model, write_policy

from controller.policy import OnnxPolicy, PolicyError, manifest_path


@pytest.fixture
def policy_file(tmp_path):
    return write_policy(tmp_path / "tiny.onnx")


def test_valid_policy_loads_and_acts(policy_file):
    pol = OnnxPolicy(policy_file)
    obs = np.array([[10.0, 0.1, 0.3, 6], [0.0, 0.0, 1.0, 1]])
    mask = np.array([[1, 1, 1], [0, 1, 1]], dtype=bool)
    torque, gear = pol.act(obs, mask)
    assert torque.shape == (2,) and gear.shape == (2,)
    assert np.all(np.abs(torque) <= pol.torque_scale_nm)
    assert gear[1] in (0, 1)  # downshift is masked in first gear
    assert pol.control_period_s == 0.1 and len(pol.gear_ratios) == 10
    assert pol.policy_id == int(pol.sha256[:8], 16)


def test_deterministic_is_mean_and_argmax(policy_file):
    pol = OnnxPolicy(policy_file)
    obs = np.array([[12.0, 0.2, -0.4, 7]])
    mask = np.ones((1, 3))
    a, b = pol.act_full(obs, mask), pol.act_full(obs, mask)
    assert a.torque_norm[0] == a.torque_mean[0] == b.torque_norm[0]
    assert a.gear_cmd[0] == (-1, 0, 1)[int(np.argmax(a.gear_probs[0]))]


def test_explore_samples_both_heads_and_reports_log_prob(policy_file):
    pol = OnnxPolicy(policy_file, explore=True, seed=3)
    obs = np.repeat([[12.0, 0.2, -0.4, 7]], 2000, axis=0)
    mask = np.ones((2000, 3))
    a = pol.act_full(obs, mask)
    assert a.torque_norm.std() > 0.01 and len(set(a.gear_cmd.tolist())) == 3
    expected = (
        -0.5 * ((a.torque_norm - a.torque_mean) / a.torque_std) ** 2
        - np.log(a.torque_std * np.sqrt(2 * np.pi))
        + np.log(a.gear_probs[np.arange(2000), a.gear_cmd + 1])
    )
    np.testing.assert_allclose(a.log_prob, expected, rtol=0, atol=1e-6)
    masked = pol.act_full(obs, np.tile([0.0, 1.0, 0.0], (2000, 1)))
    assert set(masked.gear_cmd.tolist()) == {0}


def test_truncated_file_is_refused(policy_file):
    data = policy_file.read_bytes()
    policy_file.write_bytes(data[: len(data) // 2])
    with pytest.raises(PolicyError, match="truncated or modified"):
        OnnxPolicy(policy_file)


def test_modified_byte_is_refused(policy_file):
    data = bytearray(policy_file.read_bytes())
    data[-10] ^= 0x01
    policy_file.write_bytes(bytes(data))
    with pytest.raises(PolicyError, match="does not match the manifest"):
        OnnxPolicy(policy_file)


def test_missing_manifest_is_refused(policy_file):
    manifest_path(policy_file).unlink()
    with pytest.raises(PolicyError, match="no manifest"):
        OnnxPolicy(policy_file)


def test_wrong_io_names_are_refused(tmp_path):
    p = write_policy(tmp_path / "bad.onnx", actor_model(input_names=("state", "gear_mask")))
    with pytest.raises(PolicyError, match="inputs are"):
        OnnxPolicy(p)


def test_missing_metadata_is_refused(tmp_path):
    p = write_policy(tmp_path / "bad.onnx", actor_model(metadata={"torque_scale_nm": None}))
    with pytest.raises(PolicyError, match="torque_scale_nm"):
        OnnxPolicy(p)


def test_self_test_refuses_out_of_contract_outputs(tmp_path):
    p = write_policy(tmp_path / "bad.onnx", actor_model(unbounded_mean=True))
    with pytest.raises(PolicyError, match="self-test"):
        OnnxPolicy(p)


def test_golden_outputs_in_manifest_are_checked(policy_file):
    m = json.loads(manifest_path(policy_file).read_text())
    m["selftest"] = {
        "obs": [[10.0, 0.0, 0.0, 5.0]],
        "gear_mask": [[1, 1, 1]],
        "torque_mean": [[0.9]],
        "torque_std": [[0.5]],
        "gear_logits": [[0.0, 0.0, 0.0]],
    }
    manifest_path(policy_file).write_text(json.dumps(m))
    with pytest.raises(PolicyError, match="golden"):
        OnnxPolicy(policy_file)


def test_not_onnx_is_refused(tmp_path):
    p = tmp_path / "junk.onnx"
    write_policy(p)
    p.write_bytes(b"not a model at all")
    m = json.loads(manifest_path(p).read_text())
    import hashlib

    m.update(sha256=hashlib.sha256(p.read_bytes()).hexdigest(), size_bytes=p.stat().st_size)
    manifest_path(p).write_text(json.dumps(m))
    with pytest.raises(PolicyError, match=r"not a valid ONNX file|checker"):
        OnnxPolicy(p)
