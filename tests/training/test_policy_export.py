"""ONNX export: contract, parity with torch (onnxruntime), manifest, int8, the CLI."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from training_synth import OBS_MEAN, OBS_STD, filled_replay

from training.checkpoint import save_checkpoint
from training.config import LearnerConfig
from training.export import (
    PolicyMetadata,
    Provenance,
    export_policy,
    main,
    read_manifest,
)
from training.learner import Learner
from training.networks import MASKED_LOGIT, Actor

# Placeholder vehicle facts: the exporter must carry them through unchanged, whatever they are.
GEARS = (12.0, 9.0, 7.0, 5.5, 4.0, 3.0, 2.2, 1.6, 1.2, 1.0)
META = PolicyMetadata(
    torque_scale_nm=1234.5,
    control_period_s=0.2,
    dbc_sha256=hashlib.sha256(b"test dbc").hexdigest(),
    gear_ratios=GEARS,
    final_drive=3.7,
    reward_weights=(0.65, 0.095, 0.15, 0.1, 0.005),
    reward_set="A",
    provenance=Provenance(
        command="ecoshift train --preset cpu --seed 3",
        seed=3,
        git_commit="0123abc",
        wall_time_s=12.5,
        preset="cpu",
        training_cycles=4,
        training_cycle_names=("ftp_hudds",),
    ),
)


@pytest.fixture(scope="module")
def actor() -> Actor:
    """A full-size actor moved away from its initialisation so every head is non-trivial."""
    torch.manual_seed(0)
    a = Actor(OBS_MEAN, OBS_STD)
    with torch.no_grad():
        for p in a.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return a.eval()


@pytest.fixture(scope="module")
def exported(tmp_path_factory, actor):
    out = tmp_path_factory.mktemp("policy") / "rl_test.onnx"
    return export_policy(actor, out, META, int8=True, parity_states=1000)


def _random_states(n: int, seed: int):
    rng = np.random.default_rng(seed)
    obs = np.empty((n, 4), dtype=np.float32)
    obs[:, 0] = rng.uniform(0.0, 35.0, n)
    obs[:, 1] = rng.normal(0.0, 1.5, n)
    obs[:, 2] = rng.normal(0.0, 1.5, n)
    obs[:, 3] = rng.integers(1, 11, n)
    mask = (rng.random((n, 3)) > 0.3).astype(np.float32)
    mask[:, 1] = 1.0
    return obs, mask


def test_parity_onnxruntime_vs_torch_on_10k_random_states(exported, actor):
    obs, mask = _random_states(10_000, seed=123)
    sess = ort.InferenceSession(str(exported.path), providers=["CPUExecutionProvider"])
    mean, std, logits = sess.run(None, {"obs": obs, "gear_mask": mask})
    with torch.no_grad():
        ref = actor(torch.from_numpy(obs), torch.from_numpy(mask))
    assert mean.shape == (10_000, 1) and std.shape == (10_000, 1) and logits.shape == (10_000, 3)
    assert np.abs(mean[:, 0] - ref.mean.numpy()).max() <= 1e-5
    assert np.abs(std[:, 0] - ref.std.numpy()).max() <= 1e-5
    allowed = mask > 0.5
    assert np.abs(logits - ref.gear_logits.numpy())[allowed].max() <= 1e-5
    assert np.all(logits[~allowed] == np.float32(MASKED_LOGIT))
    assert np.std(mean) > 0.01 and np.std(logits[allowed]) > 0.01  # not a constant policy
    assert exported.parity["torque_mean/max_abs_diff"] <= 1e-5


def test_graph_contract_single_file_opset_and_metadata(exported, actor):
    model = onnx.load(str(exported.path), load_external_data=False)
    onnx.checker.check_model(model, full_check=True)
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    assert all(t.data_location == onnx.TensorProto.DEFAULT for t in model.graph.initializer)
    assert not any(t.external_data for t in model.graph.initializer)

    def dims(v):
        return [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]

    assert [(i.name, dims(i)) for i in model.graph.input] == [
        ("obs", ["N", 4]),
        ("gear_mask", ["N", 3]),
    ]
    assert [(o.name, dims(o)) for o in model.graph.output] == [
        ("torque_mean", ["N", 1]),
        ("torque_std", ["N", 1]),
        ("gear_logits", ["N", 3]),
    ]
    meta = {p.key: json.loads(p.value) for p in model.metadata_props}
    required = [
        "format_version",
        "obs_names",
        "obs_mean",
        "obs_std",
        "torque_scale_nm",
        "control_period_s",
        "dbc_sha256",
        "gear_ratios",
        "final_drive",
        "reward_weights",
        "reward_set",
        "provenance",
    ]
    for key in required:
        assert f"ecoshift.{key}" in meta, key
    assert all(k.startswith("ecoshift.") for k in meta)
    assert meta["ecoshift.obs_names"] == ["speed_mps", "accel_mps2", "accel_des_mps2", "gear"]
    np.testing.assert_allclose(meta["ecoshift.obs_mean"], OBS_MEAN, rtol=1e-6)
    np.testing.assert_allclose(meta["ecoshift.obs_std"], OBS_STD, rtol=1e-6)
    assert meta["ecoshift.torque_scale_nm"] == 1234.5
    assert meta["ecoshift.gear_ratios"] == list(GEARS)
    assert meta["ecoshift.final_drive"] == 3.7
    assert meta["ecoshift.reward_set"] == "A"
    assert meta["ecoshift.dbc_sha256"] == META.dbc_sha256
    prov = meta["ecoshift.provenance"]
    for key in ("command", "seed", "git_commit", "wall_time_s", "preset", "training_cycles"):
        assert key in prov, key
    assert prov["seed"] == 3 and prov["training_cycle_names"] == ["ftp_hudds"]
    assert meta["ecoshift.quantization"] == "none"


def test_normalisation_in_graph_uses_the_metadata_constants(exported):
    """The controller can rebuild the normalised input from metadata alone."""
    model = onnx.load(str(exported.path))
    meta = {p.key: json.loads(p.value) for p in model.metadata_props}
    inits = {t.name: onnx.numpy_helper.to_array(t) for t in model.graph.initializer}
    np.testing.assert_array_equal(inits["obs_mean"], np.float32(meta["ecoshift.obs_mean"]))
    np.testing.assert_array_equal(inits["obs_std"], np.float32(meta["ecoshift.obs_std"]))


def test_manifest_hash_size_and_io(exported):
    manifest = json.loads(exported.manifest_path.read_text())
    data = exported.path.read_bytes()
    assert exported.manifest_path.name == "rl_test.manifest.json"
    assert manifest["sha256"] == hashlib.sha256(data).hexdigest() == exported.sha256
    assert manifest["size_bytes"] == len(data)
    assert manifest["file"] == "rl_test.onnx"
    assert [i["name"] for i in manifest["inputs"]] == ["obs", "gear_mask"]
    assert [o["shape"] for o in manifest["outputs"]] == [["N", 1], ["N", 1], ["N", 3]]
    assert manifest["metadata"]["ecoshift.reward_weights"] == list(META.reward_weights)
    assert read_manifest(exported.path)["sha256"] == exported.sha256


def test_tampered_or_truncated_file_is_refused(tmp_path, actor):
    rep = export_policy(actor, tmp_path / "p.onnx", META, parity_states=100)
    data = bytearray(rep.path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    rep.path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="sha256"):
        read_manifest(rep.path)
    rep.path.write_bytes(bytes(data[:-10]))
    with pytest.raises(ValueError, match="bytes"):
        read_manifest(rep.path)


def test_int8_export_reports_accuracy(exported):
    q = exported.int8
    assert q is not None and q.path.name == "rl_test.int8.onnx"
    assert q.manifest_path.name == "rl_test.int8.manifest.json"
    assert read_manifest(q.path)["sha256"] == q.sha256
    assert q.size_bytes < 0.5 * exported.size_bytes
    acc = q.accuracy_vs_float
    for key in ("torque_mean", "torque_std", "gear_logits"):
        assert 0.0 < acc[f"{key}/mean_abs_diff"] <= acc[f"{key}/max_abs_diff"]
    # int8 is approximate but must still be the same policy, masked entries untouched
    assert acc["torque_mean/max_abs_diff"] < 0.1
    assert acc["gear_probs/max_abs_diff"] < 0.1
    assert acc["masked_entries_exact"] == 1.0
    model = onnx.load(str(q.path))
    assert {n.op_type for n in model.graph.node} & {"MatMulInteger", "DynamicQuantizeLinear"}
    meta = {p.key: json.loads(p.value) for p in model.metadata_props}
    assert meta["ecoshift.quantization"] == "int8-dynamic"


def test_bad_metadata_names_the_field():
    from dataclasses import replace

    with pytest.raises(ValueError, match="dbc_sha256"):
        replace(META, dbc_sha256="xyz")
    with pytest.raises(ValueError, match="reward_weights"):
        replace(META, reward_weights=(1.0, 2.0))
    with pytest.raises(ValueError, match="reward_set"):
        replace(META, reward_set="C")
    with pytest.raises(ValueError, match="torque_scale_nm"):
        replace(META, torque_scale_nm=float("nan"))


def _checkpoint(tmp_path, run):
    cfg = LearnerConfig(hidden_sizes=(32, 32, 32), sequences_per_batch=4, retrace_steps=5)
    learner = Learner(cfg, OBS_MEAN, OBS_STD, seed=11)
    learner.update(filled_replay(window=5).sample(4))
    return save_checkpoint(tmp_path / "ckpt.pt", learner, run=run), learner


def test_cli_exports_from_checkpoint_with_run_record(tmp_path, capsys):
    dbc = tmp_path / "x.dbc"
    dbc.write_bytes(b'VERSION ""\n')
    run = {
        "torque_scale_nm": 999.0,
        "control_period_s": 0.1,
        "gear_ratios": list(GEARS),
        "final_drive": 4.1,
        "reward_weights": [0.65, 0.055, 0.15, 0.14, 0.005],
        "reward_set": "B",
        "command": "ecoshift train --preset cpu",
        "git_commit": "feedbeef",
        "wall_time_s": 100.0,
        "preset": "cpu",
        "training_cycles": 2,
    }
    ckpt, learner = _checkpoint(tmp_path, run)
    out = tmp_path / "policies" / "rl_b.onnx"
    rc = main(["--checkpoint", str(ckpt), "-o", str(out), "--dbc", str(dbc), "--int8",
               "--parity-states", "500", "--final-drive", "4.2"])  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    assert "onnxruntime vs torch" in text and "int8 vs float32" in text
    manifest = read_manifest(out)
    meta = manifest["metadata"]
    assert meta["ecoshift.final_drive"] == 4.2  # flag overrides the run record
    assert meta["ecoshift.torque_scale_nm"] == 999.0
    assert meta["ecoshift.reward_set"] == "B"
    assert meta["ecoshift.dbc_sha256"] == hashlib.sha256(dbc.read_bytes()).hexdigest()
    assert meta["ecoshift.provenance"]["seed"] == 11  # from the checkpoint
    assert meta["ecoshift.provenance"]["learner_updates"] == 1
    assert meta["ecoshift.provenance"]["export_command"].startswith("ecoshift export --checkpoint")
    assert meta["ecoshift.provenance"]["git_commit"] == "feedbeef"  # the run's, not this tree's
    obs, mask = _random_states(200, seed=1)
    got = ort.InferenceSession(str(out)).run(["torque_mean"], {"obs": obs, "gear_mask": mask})[0]
    with torch.no_grad():
        ref = learner.actor(torch.from_numpy(obs), torch.from_numpy(mask)).mean.numpy()
    assert np.abs(got[:, 0] - ref).max() <= 1e-5
    assert (tmp_path / "policies" / "rl_b.int8.onnx").is_file()


def test_cli_missing_value_is_an_error_naming_the_flag(tmp_path, capsys):
    ckpt, _ = _checkpoint(tmp_path, run={})
    rc = main(["--checkpoint", str(ckpt), "-o", str(tmp_path / "p.onnx"),
               "--dbc-sha256", "0" * 64])  # fmt: skip
    assert rc == 2
    assert "missing --command" in capsys.readouterr().err
    rc = main(["--checkpoint", str(ckpt), "-o", str(tmp_path / "p.onnx"), "--dbc-sha256",
               "0" * 64, "--command", "x", "--wall-time-s", "1", "--preset", "cpu",
               "--training-cycles", "1", "--control-period-s", "0.1", "--gear-ratios", "3,2,1",
               "--final-drive", "4", "--reward-weights", "1,1,1,1,1",
               "--reward-set", "A"])  # fmt: skip
    assert rc == 2
    assert "--torque-scale-nm" in capsys.readouterr().err
    assert not (tmp_path / "p.onnx").exists()


def test_cli_bad_checkpoint_is_an_error_naming_the_file(tmp_path, capsys):
    bad = tmp_path / "junk.pt"
    bad.write_bytes(b"not a checkpoint")
    rc = main(["--checkpoint", str(bad), "-o", str(tmp_path / "p.onnx")])
    assert rc == 2
    assert "junk.pt" in capsys.readouterr().err


def test_cli_bad_checkpoints_say_what_the_file_is(tmp_path, capsys, exported):
    """A text file, an ONNX policy, a truncated checkpoint, an empty file: each message says
    what the file is and what export expects, and never suggests weights_only=False."""
    ckpt, _ = _checkpoint(tmp_path, run={})
    cases = {
        "notes.pt": (b"hello, this is text\n", "a text file"),
        "policy.pt": (exported.path.read_bytes(), "an ONNX policy file"),
        "half.pt": (ckpt.read_bytes()[: ckpt.stat().st_size // 2], "a truncated or damaged"),
        "empty.pt": (b"", "an empty file"),
    }
    for name, (data, what) in cases.items():
        (tmp_path / name).write_bytes(data)
        rc = main(["--checkpoint", str(tmp_path / name), "-o", str(tmp_path / "p.onnx")])
        err = capsys.readouterr().err
        assert rc == 2, name
        assert f"{tmp_path / name}: {what}" in err and "expected a training checkpoint" in err
        assert "weights_only" not in err and len(err.strip().splitlines()) == 1, err
    rc = main(["--checkpoint", str(exported.path), "-o", str(tmp_path / "p.onnx")])
    assert rc == 2 and "an ONNX policy file" in capsys.readouterr().err
    rc = main(["--checkpoint", str(tmp_path / "nope.pt"), "-o", str(tmp_path / "p.onnx")])
    assert rc == 2 and f"{tmp_path / 'nope.pt'}: no such checkpoint file" in capsys.readouterr().err


def test_exported_files_get_the_umask_mode_not_0600(tmp_path, actor):
    """mkstemp makes 0600 files; a policy file must be readable like any file the user makes."""
    import os

    old = os.umask(0o022)
    try:
        rep = export_policy(actor, tmp_path / "p.onnx", META, parity_states=10)
        ckpt, _ = _checkpoint(tmp_path, run={})
    finally:
        os.umask(old)
    for path in (rep.path, rep.manifest_path, ckpt):
        assert (path.stat().st_mode & 0o777) == 0o644, path


def test_large_gear_logits_are_judged_by_their_probabilities(tmp_path):
    """A trained gear head reaches logits of ~50, where float32 round-off alone exceeds 1e-5
    absolute; the export judges the action distribution (probabilities to 1e-5), not the
    logits' float32 round-off."""
    torch.manual_seed(1)
    a = Actor(OBS_MEAN, OBS_STD)
    with torch.no_grad():
        for p in a.parameters():
            p.add_(0.05 * torch.randn_like(p))
        a.gear_head.weight.mul_(20.0)
    a.eval()
    rep = export_policy(a, tmp_path / "big.onnx", META, parity_states=2000)
    assert rep.parity["gear_logits/max_abs_diff"] > 1e-5  # the old rule would refuse it
    assert rep.parity["gear_logits/max_rel_diff"] < 1e-4  # round-off, reported
    assert rep.parity["gear_probs/max_abs_diff"] <= 1e-5
    obs, mask = _random_states(2000, seed=5)
    with torch.no_grad():
        logits = a(torch.from_numpy(obs), torch.from_numpy(mask)).gear_logits.numpy()
    assert np.abs(logits[mask > 0.5]).max() > 20.0  # really large logits


def test_run_records_from_before_the_decision_period_key_still_load(tmp_path, small_config):
    from training.checkpoint import load_checkpoint
    from training.learner import Learner

    learner = Learner(small_config, OBS_MEAN, OBS_STD, seed=0)
    old = save_checkpoint(tmp_path / "old.pt", learner, None, {"loop": {"gear_decision_steps": 10}})
    assert load_checkpoint(old)["run"]["gear_decision_steps"] == 10
    new = save_checkpoint(tmp_path / "new.pt", learner, None, {"gear_decision_steps": 5})
    assert load_checkpoint(new)["run"]["gear_decision_steps"] == 5
