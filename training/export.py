"""Export the actor as the controller's policy file: one ONNX file + a SHA-256 manifest.

Contract (the controller, which never imports torch, relies on it exactly):

inputs
  ``obs``        float32 [N, 4] PHYSICAL units [V_e m/s, A_e m/s^2, A_des m/s^2, n_g 1..10];
                 the normalisation is inside the graph (constants also in the metadata).
  ``gear_mask``  float32 [N, 3] (down, hold, up), 1 = allowed.
outputs
  ``torque_mean`` float32 [N, 1] normalised torque, tanh-bounded.
  ``torque_std``  float32 [N, 1] normalised, std_min + (1 - std_min) sigmoid.
  ``gear_logits`` float32 [N, 3], forbidden entries exactly -1e9.
metadata_props
  keys prefixed ``ecoshift.``, values JSON-encoded: format_version, obs_names, obs_mean,
  obs_std, torque_scale_nm, control_period_s, dbc_sha256, gear_ratios, final_drive,
  reward_weights, reward_set, provenance, plus gear_commands, masked_logit, torque_std_min,
  quantization.
manifest
  ``<name>.manifest.json`` beside ``<name>.onnx``: sha256, size_bytes, opset, input/output
  names and shapes, and the decoded metadata.

The graph is written with ``onnx.helper`` straight from the actor's weights rather than through
``torch.onnx.export``: torch 2.13's default exporter needs onnxscript (not installed) and the
TorchScript one is deprecated. Every export is checked against the torch actor with
onnxruntime on random states and refused above :data:`PARITY_TOLERANCE`.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import re
import shlex
import subprocess
import sys
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper
from torch import nn

from training.networks import MASKED_LOGIT, NUM_GEAR_COMMANDS, OBS_DIM, OBS_NAMES, Actor

__all__ = [
    "PARITY_TOLERANCE",
    "ExportReport",
    "PolicyMetadata",
    "Provenance",
    "QuantReport",
    "actor_to_onnx",
    "export_policy",
    "main",
    "random_policy_inputs",
    "read_manifest",
]

FORMAT_VERSION = 1
METADATA_PREFIX = "ecoshift."
PARITY_TOLERANCE = 1e-5
INPUTS = (("obs", OBS_DIM), ("gear_mask", NUM_GEAR_COMMANDS))
OUTPUTS = (("torque_mean", 1), ("torque_std", 1), ("gear_logits", NUM_GEAR_COMMANDS))
GEAR_COMMANDS = ("down", "hold", "up")
_SHA256_RE = re.compile(r"^[0-9a-f]{64}$")


# --------------------------------------------------------------------------- metadata


@dataclass(frozen=True)
class Provenance:
    """Where a policy came from; recorded in ``ecoshift.provenance``."""

    command: str
    """The training command line, verbatim."""
    seed: int
    """Training seed."""
    git_commit: str
    """Commit of the training code (``git rev-parse HEAD``; "+dirty" if the tree was dirty)."""
    wall_time_s: float
    """Training wall time in seconds."""
    preset: str
    """Learner preset name (``paper``, ``cpu``)."""
    training_cycles: int
    """Training cycles (passes over the training drive cycle) completed."""
    training_cycle_names: tuple[str, ...] = ()
    """Drive cycles trained on, e.g. ("ftp_hudds",)."""
    learner_updates: int = 0
    """Learner updates performed (from the checkpoint)."""
    export_command: str = ""
    """The export command line."""
    export_git_commit: str = ""
    """Commit of the tree the export ran from (may differ from git_commit)."""
    selection: str = ""
    """How this checkpoint was chosen among the run's evaluations (the rule, the cycle it was
    judged on, the pick and the final policy's figures), so a reader can tell a peak from the
    end of the run and check that no held-out cycle took part."""

    def __post_init__(self) -> None:
        if not math.isfinite(self.wall_time_s) or self.wall_time_s < 0:
            raise ValueError(f"Provenance.wall_time_s={self.wall_time_s!r} must be finite, >= 0")
        if self.training_cycles < 0:
            raise ValueError(f"Provenance.training_cycles={self.training_cycles!r} must be >= 0")
        if not self.command:
            raise ValueError("Provenance.command must be the non-empty training command")
        if not self.git_commit:
            raise ValueError("Provenance.git_commit must be non-empty")


@dataclass(frozen=True)
class PolicyMetadata:
    """Vehicle, reward and provenance facts the controller needs beside the weights.

    None of these is invented by the exporter: they come from the training run (its checkpoint
    ``run`` dict) or from the export command line.
    """

    torque_scale_nm: float
    """Physical wheel torque per normalised unit: T_t = clip(torque_norm, -1, 1) * scale."""
    control_period_s: float
    """Control period the policy was trained at."""
    dbc_sha256: str
    """SHA-256 (hex) of the DBC file the run used."""
    gear_ratios: tuple[float, ...]
    """Gearbox ratios, gear 1 first."""
    final_drive: float
    """Final-drive ratio."""
    reward_weights: tuple[float, ...]
    """Eq. (7) weights [W_A, W_Tt, W_fr, W_g, W_pr]."""
    reward_set: str
    """Name of the weight set: "A" or "B"."""
    provenance: Provenance
    """Training provenance."""
    gear_decision_steps: int = 1
    """Gear decision period in control steps: the policy may shift only on every k-th control
    cycle (shifts masked in between), as it was trained; 1 = every cycle (the paper)."""

    def __post_init__(self) -> None:
        def bad(name: str, rule: str) -> ValueError:
            return ValueError(f"PolicyMetadata.{name}={getattr(self, name)!r}: {rule}")

        for name in ("torque_scale_nm", "control_period_s", "final_drive"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise bad(name, "must be a finite number > 0")
        if not _SHA256_RE.match(self.dbc_sha256):
            raise bad("dbc_sha256", "must be 64 lowercase hex digits")
        if len(self.gear_ratios) < 2 or not all(
            math.isfinite(r) and r > 0 for r in self.gear_ratios
        ):
            raise bad("gear_ratios", "must be >= 2 finite ratios > 0")
        if len(self.reward_weights) != 5 or not all(
            math.isfinite(w) and w >= 0 for w in self.reward_weights
        ):
            raise bad(
                "reward_weights", "must be 5 finite weights >= 0 [W_A, W_Tt, W_fr, W_g, W_pr]"
            )
        if self.reward_set not in ("A", "B"):
            raise bad("reward_set", 'must be "A" or "B"')
        if not (isinstance(self.gear_decision_steps, int) and self.gear_decision_steps >= 1):
            raise bad("gear_decision_steps", "must be an int >= 1")


def _metadata_props(meta: PolicyMetadata, actor: Actor, quantization: str) -> dict[str, Any]:
    return {
        "format_version": FORMAT_VERSION,
        "obs_names": list(OBS_NAMES),
        "obs_mean": [float(x) for x in actor.normaliser.mean.tolist()],
        "obs_std": [float(x) for x in actor.normaliser.std.tolist()],
        "torque_scale_nm": float(meta.torque_scale_nm),
        "control_period_s": float(meta.control_period_s),
        "gear_decision_steps": int(meta.gear_decision_steps),
        "dbc_sha256": meta.dbc_sha256,
        "gear_ratios": [float(r) for r in meta.gear_ratios],
        "final_drive": float(meta.final_drive),
        "reward_weights": [float(w) for w in meta.reward_weights],
        "reward_set": meta.reward_set,
        "provenance": {
            **asdict(meta.provenance),
            "training_cycle_names": list(meta.provenance.training_cycle_names),
        },
        "gear_commands": list(GEAR_COMMANDS),
        "masked_logit": MASKED_LOGIT,
        "torque_std_min": actor.std_min,
        "quantization": quantization,
    }


def _set_metadata(model: onnx.ModelProto, props: dict[str, Any]) -> None:
    del model.metadata_props[:]
    for key, value in props.items():
        entry = model.metadata_props.add()
        entry.key = METADATA_PREFIX + key
        entry.value = json.dumps(value, sort_keys=True)


# --------------------------------------------------------------------------- graph


def actor_to_onnx(actor: Actor, opset: int = 17) -> onnx.ModelProto:
    """Build the ONNX graph of ``actor`` (normalisation, trunk, both heads, gear mask).

    Mirrors :meth:`training.networks.Actor.forward` op for op; the parity check in
    :func:`export_policy` and the tests hold the two together.
    """
    if opset < 17:
        raise ValueError(f"opset={opset} < 17 is not supported by the policy contract")
    actor = actor.eval()
    inits: list[TensorProto] = []
    nodes: list[onnx.NodeProto] = []

    def const(name: str, array: np.ndarray) -> str:
        inits.append(numpy_helper.from_array(np.asarray(array, dtype=np.float32), name))
        return name

    def linear(x: str, lin: nn.Linear, name: str) -> str:
        w = const(f"{name}.weight_t", lin.weight.detach().numpy().T)
        b = const(f"{name}.bias", lin.bias.detach().numpy())
        nodes.append(helper.make_node("MatMul", [x, w], [f"{name}.mm"], name=f"{name}/MatMul"))
        nodes.append(
            helper.make_node("Add", [f"{name}.mm", b], [f"{name}.out"], name=f"{name}/Add")
        )
        return f"{name}.out"

    mean = const("obs_mean", actor.normaliser.mean.numpy())
    std = const("obs_std", actor.normaliser.std.numpy())
    nodes.append(helper.make_node("Sub", ["obs", mean], ["obs_centered"], name="norm/Sub"))
    nodes.append(helper.make_node("Div", ["obs_centered", std], ["obs_norm"], name="norm/Div"))
    h = "obs_norm"
    for i, layer in enumerate(actor.trunk):
        if isinstance(layer, nn.Linear):
            h = linear(h, layer, f"trunk.{i}")
        elif isinstance(layer, nn.ELU):
            out = f"trunk.{i}.elu"
            nodes.append(helper.make_node("Elu", [h], [out], alpha=float(layer.alpha), name=out))
            h = out
        else:
            raise TypeError(f"actor_to_onnx: unsupported trunk layer {type(layer).__name__}")

    t = linear(h, actor.torque_head, "torque_head")
    starts0 = helper.make_tensor("slice_0", TensorProto.INT64, [1], [0])
    starts1 = helper.make_tensor("slice_1", TensorProto.INT64, [1], [1])
    ends2 = helper.make_tensor("slice_2", TensorProto.INT64, [1], [2])
    axes = helper.make_tensor("slice_axis", TensorProto.INT64, [1], [1])
    inits.extend([starts0, starts1, ends2, axes])
    nodes.append(
        helper.make_node(
            "Slice", [t, "slice_0", "slice_1", "slice_axis"], ["mean_pre"], name="mean/Slice"
        )
    )
    nodes.append(
        helper.make_node(
            "Slice", [t, "slice_1", "slice_2", "slice_axis"], ["std_pre"], name="std/Slice"
        )
    )
    nodes.append(helper.make_node("Tanh", ["mean_pre"], ["torque_mean"], name="mean/Tanh"))
    nodes.append(helper.make_node("Sigmoid", ["std_pre"], ["std_sig"], name="std/Sigmoid"))
    scale = const("std_scale", np.array(1.0 - actor.std_min, dtype=np.float32))
    floor = const("std_floor", np.array(actor.std_min, dtype=np.float32))
    nodes.append(helper.make_node("Mul", ["std_sig", scale], ["std_scaled"], name="std/Mul"))
    nodes.append(helper.make_node("Add", ["std_scaled", floor], ["torque_std"], name="std/Add"))

    logits = linear(h, actor.gear_head, "gear_head")
    half = const("mask_threshold", np.array(0.5, dtype=np.float32))
    masked = const("masked_logit", np.array(MASKED_LOGIT, dtype=np.float32))
    nodes.append(
        helper.make_node("Greater", ["gear_mask", half], ["gear_allowed"], name="mask/Greater")
    )
    nodes.append(
        helper.make_node(
            "Where", ["gear_allowed", logits, masked], ["gear_logits"], name="mask/Where"
        )
    )

    graph = helper.make_graph(
        nodes,
        "ecoshift_actor",
        inputs=[helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N", d]) for n, d in INPUTS],
        outputs=[helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N", d]) for n, d in OUTPUTS],
        initializer=inits,
    )
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", opset)],
        producer_name="ecoshift.training.export",
        producer_version=str(FORMAT_VERSION),
        doc_string="ecoshift hybrid MPO actor: Gaussian torque + masked 3-way gear command",
    )
    model.ir_version = min(model.ir_version, 9)  # readable by older onnxruntime releases
    onnx.checker.check_model(model, full_check=True)
    return model


# --------------------------------------------------------------------------- parity


def random_policy_inputs(
    n: int, obs_mean: np.ndarray, obs_std: np.ndarray, num_gears: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Random (obs, gear_mask) for parity checks: continuous columns mean +- 3 std, gear an
    integer in 1..num_gears, "hold" always allowed, down/up forbidden in the lowest/top gear
    and otherwise forbidden at random 20% of the time (as during a shift)."""
    rng = np.random.default_rng(seed)
    obs = (obs_mean + obs_std * rng.uniform(-3.0, 3.0, size=(n, OBS_DIM))).astype(np.float32)
    obs[:, 3] = rng.integers(1, num_gears + 1, size=n)
    mask = (rng.random((n, NUM_GEAR_COMMANDS)) > 0.2).astype(np.float32)
    mask[:, 1] = 1.0
    mask[obs[:, 3] == 1, 0] = 0.0
    mask[obs[:, 3] == num_gears, 2] = 0.0
    return obs, mask


def _torch_outputs(actor: Actor, obs: np.ndarray, mask: np.ndarray) -> dict[str, np.ndarray]:
    with torch.no_grad():
        out = actor(torch.from_numpy(obs), torch.from_numpy(mask))
    return {
        "torque_mean": out.mean[:, None].numpy(),
        "torque_std": out.std[:, None].numpy(),
        "gear_logits": out.gear_logits.numpy(),
    }


def _ort_outputs(model_bytes: bytes, obs: np.ndarray, mask: np.ndarray) -> dict[str, np.ndarray]:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(model_bytes, opts, providers=["CPUExecutionProvider"])
    names = [o for o, _ in OUTPUTS]
    vals = sess.run(names, {"obs": obs, "gear_mask": mask})
    return dict(zip(names, vals, strict=True))


def _softmax(logits: np.ndarray) -> np.ndarray:
    z = logits - logits.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def _compare(
    ref: dict[str, np.ndarray], got: dict[str, np.ndarray], mask: np.ndarray
) -> dict[str, float]:
    """Max/mean abs differences per output; logits compared on allowed entries, and the
    masked entries must be exactly MASKED_LOGIT in ``got``."""
    allowed = mask > 0.5
    res: dict[str, float] = {}
    for name in ("torque_mean", "torque_std"):
        d = np.abs(ref[name].astype(np.float64) - got[name].astype(np.float64))
        res[f"{name}/max_abs_diff"] = float(d.max())
        res[f"{name}/mean_abs_diff"] = float(d.mean())
    d = np.abs(ref["gear_logits"].astype(np.float64) - got["gear_logits"].astype(np.float64))[
        allowed
    ]
    res["gear_logits/max_abs_diff"] = float(d.max())
    res["gear_logits/mean_abs_diff"] = float(d.mean())
    row_scale = np.where(allowed, np.abs(ref["gear_logits"].astype(np.float64)), 0.0).max(-1)
    scale = np.broadcast_to(np.maximum(row_scale, 1.0)[:, None], allowed.shape)[allowed]
    res["gear_logits/max_rel_diff"] = float((d / scale).max())
    dp = np.abs(
        _softmax(ref["gear_logits"].astype(np.float64))
        - _softmax(got["gear_logits"].astype(np.float64))
    )
    res["gear_probs/max_abs_diff"] = float(dp.max())
    res["gear_probs/mean_abs_diff"] = float(dp.mean())
    res["gear_argmax/disagreement_rate"] = float(
        np.mean(ref["gear_logits"].argmax(-1) != got["gear_logits"].argmax(-1))
    )
    res["masked_entries_exact"] = float(
        np.all(got["gear_logits"][~allowed] == np.float32(MASKED_LOGIT))
    )
    return res


# --------------------------------------------------------------------------- writing


@dataclass(frozen=True)
class QuantReport:
    """The int8 (dynamic quantisation) file and its accuracy against the float32 graph."""

    path: Path
    manifest_path: Path
    sha256: str
    size_bytes: int
    accuracy_vs_float: dict[str, float]
    accuracy_vs_torch: dict[str, float]


@dataclass(frozen=True)
class ExportReport:
    """What :func:`export_policy` wrote and how well it matches the torch actor."""

    path: Path
    manifest_path: Path
    sha256: str
    size_bytes: int
    parity_states: int
    parity: dict[str, float]
    int8: QuantReport | None = None
    metadata: dict[str, Any] = field(default_factory=dict)


def umask_file_mode() -> int:
    """The mode ``open()`` would give a new file (0o666 minus the umask). ``mkstemp`` makes its
    files 0600, which would leave policy files unreadable to the rest of a team or a service."""
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, umask_file_mode())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def manifest_path_for(onnx_path: str | Path) -> Path:
    """``dir/name.onnx`` -> ``dir/name.manifest.json``."""
    p = Path(onnx_path)
    return p.with_name(p.stem + ".manifest.json")


def _write_policy(path: Path, model: onnx.ModelProto) -> tuple[bytes, str, Path]:
    opset = max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))
    data = model.SerializeToString()
    _atomic_write(path, data)
    sha = hashlib.sha256(data).hexdigest()
    manifest = {
        "format": "ecoshift.policy-manifest/1",
        "file": path.name,
        "sha256": sha,
        "size_bytes": len(data),
        "opset": opset,
        "inputs": [{"name": n, "dtype": "float32", "shape": ["N", d]} for n, d in INPUTS],
        "outputs": [{"name": n, "dtype": "float32", "shape": ["N", d]} for n, d in OUTPUTS],
        "metadata": {p.key: json.loads(p.value) for p in model.metadata_props},
    }
    mpath = manifest_path_for(path)
    _atomic_write(mpath, (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode())
    return data, sha, mpath


def export_policy(
    actor: Actor,
    path: str | Path,
    metadata: PolicyMetadata,
    *,
    opset: int = 17,
    int8: bool = False,
    parity_states: int = 10_000,
    seed: int = 0,
) -> ExportReport:
    """Write ``path`` (.onnx) and its manifest; optionally ``<stem>.int8.onnx`` and manifest.

    The float32 graph is checked against ``actor`` on ``parity_states`` random states with
    onnxruntime; a max abs difference above :data:`PARITY_TOLERANCE` on the torque mean, the
    torque std or the gear probabilities (or a masked logit that is not exactly -1e9) raises and
    leaves no file behind. The int8 file is
    not held to that tolerance: its accuracy is measured and reported instead.
    """
    path = Path(path)
    if path.suffix != ".onnx":
        raise ValueError(f"export path {path} must end in .onnx")
    if parity_states < 1:
        raise ValueError(f"parity_states={parity_states!r} must be >= 1")
    model = actor_to_onnx(actor, opset=opset)
    _set_metadata(model, _metadata_props(metadata, actor, "none"))
    model_bytes = model.SerializeToString()

    obs, mask = random_policy_inputs(
        parity_states,
        actor.normaliser.mean.numpy(),
        actor.normaliser.std.numpy(),
        len(metadata.gear_ratios),
        seed=seed,
    )
    ref = _torch_outputs(actor, obs, mask)
    parity = _compare(ref, _ort_outputs(model_bytes, obs, mask), mask)
    # The action distribution is held to the absolute tolerance: torque mean and std, gear
    # probabilities. The logits are only its (unbounded, shift-invariant) parameterisation: a
    # trained gear head reaches |logit| ~ 50, where float32 round-off alone is ~1e-5; they are
    # reported (absolute and relative to the row's largest logit), not judged.
    worst = max(
        parity["torque_mean/max_abs_diff"],
        parity["torque_std/max_abs_diff"],
        parity["gear_probs/max_abs_diff"],
    )
    if worst > PARITY_TOLERANCE or parity["masked_entries_exact"] != 1.0:
        raise RuntimeError(
            f"ONNX/torch parity failed for {path}: max diff {worst:.3g} > "
            f"{PARITY_TOLERANCE} or masked logits not exact; nothing written. Details: {parity}"
        )
    data, sha, mpath = _write_policy(path, model)

    qreport = None
    if int8:
        qreport = _export_int8(path, model, actor, metadata, obs, mask, ref)
    return ExportReport(
        path=path,
        manifest_path=mpath,
        sha256=sha,
        size_bytes=len(data),
        parity_states=parity_states,
        parity=parity,
        int8=qreport,
        metadata={p.key: json.loads(p.value) for p in model.metadata_props},
    )


def _export_int8(
    path: Path,
    model: onnx.ModelProto,
    actor: Actor,
    metadata: PolicyMetadata,
    obs: np.ndarray,
    mask: np.ndarray,
    ref: dict[str, np.ndarray],
) -> QuantReport:
    from onnxruntime.quantization import QuantType, quantize_dynamic
    from onnxruntime.quantization.shape_inference import quant_pre_process

    qpath = path.with_name(path.stem + ".int8.onnx")
    with tempfile.TemporaryDirectory() as tmp:
        fin = Path(tmp) / "float.onnx"
        fpre = Path(tmp) / "pre.onnx"
        fout = Path(tmp) / "int8.onnx"
        onnx.save_model(model, fin)
        # Shape inference + graph optimisation first, as onnxruntime recommends for quantising.
        quant_pre_process(fin, fpre)
        # Weights int8 per tensor; activations quantised to uint8 at run time.
        quantize_dynamic(fpre, fout, weight_type=QuantType.QInt8)
        qmodel = onnx.load_model(fout)
    _set_metadata(qmodel, _metadata_props(metadata, actor, "int8-dynamic"))
    onnx.checker.check_model(qmodel, full_check=True)
    got = _ort_outputs(qmodel.SerializeToString(), obs, mask)
    float_out = _ort_outputs(model.SerializeToString(), obs, mask)
    data, sha, mpath = _write_policy(qpath, qmodel)
    return QuantReport(
        path=qpath,
        manifest_path=mpath,
        sha256=sha,
        size_bytes=len(data),
        accuracy_vs_float=_compare(float_out, got, mask),
        accuracy_vs_torch=_compare(ref, got, mask),
    )


def read_manifest(onnx_path: str | Path) -> dict[str, Any]:
    """Load the manifest beside ``onnx_path`` and verify size and SHA-256 of the ONNX file.

    Torch-free (the controller's loader may copy it). Raises ValueError naming the file on a
    missing manifest, a size mismatch or a hash mismatch.
    """
    p = Path(onnx_path)
    mpath = manifest_path_for(p)
    if not mpath.is_file():
        raise ValueError(f"policy {p}: manifest {mpath} not found")
    manifest = json.loads(mpath.read_text())
    data = p.read_bytes()
    if len(data) != manifest["size_bytes"]:
        raise ValueError(f"policy {p}: {len(data)} bytes, manifest says {manifest['size_bytes']}")
    sha = hashlib.sha256(data).hexdigest()
    if sha != manifest["sha256"]:
        raise ValueError(f"policy {p}: sha256 {sha} != manifest {manifest['sha256']}")
    return manifest


# --------------------------------------------------------------------------- CLI


def _git_commit() -> str:
    """HEAD of the current repository, "+dirty" if modified, "unknown" outside git."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _float_list(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ecoshift export",
        description=(
            "Write a policy file (ONNX + manifest) from a training checkpoint. Values not given "
            "as flags are taken from the checkpoint's 'run' record; a value found in neither is "
            "an error naming the flag."
        ),
    )
    p.add_argument("--checkpoint", required=True, type=Path, help="training checkpoint (.pt)")
    p.add_argument(
        "-o", "--output", required=True, type=Path, help="output policy, e.g. policies/rl_a.onnx"
    )
    dbc = p.add_mutually_exclusive_group()
    dbc.add_argument("--dbc", type=Path, help="DBC file whose SHA-256 goes into the metadata")
    dbc.add_argument("--dbc-sha256", help="SHA-256 of the DBC, if the file is not at hand")
    p.add_argument("--torque-scale-nm", type=float, help="wheel torque per normalised unit [N m]")
    p.add_argument("--control-period-s", type=float, help="control period [s]")
    p.add_argument(
        "--gear-ratios", type=_float_list, help="comma-separated gearbox ratios, gear 1 first"
    )
    p.add_argument("--final-drive", type=float, help="final-drive ratio")
    p.add_argument("--reward-weights", type=_float_list, help="W_A,W_Tt,W_fr,W_g,W_pr")
    p.add_argument("--reward-set", choices=("A", "B"), help="reward weight set name")
    p.add_argument("--command", help="training command (provenance)")
    p.add_argument("--seed", type=int, help="training seed (default: the checkpoint's)")
    p.add_argument(
        "--git-commit", help="training commit (default: the run's, else this tree's HEAD)"
    )
    p.add_argument("--wall-time-s", type=float, help="training wall time [s]")
    p.add_argument("--preset", help="learner preset name")
    p.add_argument("--training-cycles", type=int, help="training cycles completed")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (>= 17, default 17)")
    p.add_argument("--int8", action="store_true", help="also write <name>.int8.onnx (dynamic int8)")
    p.add_argument(
        "--parity-states", type=int, default=10_000, help="random states for the parity check"
    )
    p.add_argument(
        "--c",
        type=Path,
        metavar="DIR",
        help="also write the actor of the new policy file as C99 (ecoshift_policy.c/.h; int8 "
        "weights with --int8); `ecoshift export --c DIR --policy P.onnx` does it without torch",
    )
    return p


def _resolve(
    args: argparse.Namespace,
    run: dict[str, Any],
    ckpt_seed: int,
    updates: int,
    argv: list[str],
) -> PolicyMetadata:
    def pick(attr: str, key: str, flag: str, default: Any = None) -> Any:
        v = getattr(args, attr)
        if v is None:
            v = run.get(key, default)
        if v is None:
            raise ValueError(f"missing {flag}: not given and not in the checkpoint's 'run' record")
        return v

    if args.dbc is not None:
        if not args.dbc.is_file():
            raise ValueError(f"--dbc {args.dbc}: file not found")
        dbc_sha = hashlib.sha256(args.dbc.read_bytes()).hexdigest()
    else:
        dbc_sha = pick("dbc_sha256", "dbc_sha256", "--dbc/--dbc-sha256")
    prov = Provenance(
        command=str(pick("command", "command", "--command")),
        seed=int(pick("seed", "seed", "--seed", ckpt_seed)),
        git_commit=str(pick("git_commit", "git_commit", "--git-commit", _git_commit())),
        wall_time_s=float(pick("wall_time_s", "wall_time_s", "--wall-time-s")),
        preset=str(pick("preset", "preset", "--preset")),
        training_cycles=int(pick("training_cycles", "training_cycles", "--training-cycles")),
        training_cycle_names=tuple(run.get("training_cycle_names", ())),
        learner_updates=int(updates),
        export_command=shlex.join(["ecoshift", "export", *argv]),
        export_git_commit=_git_commit(),
        selection=str(run.get("selection", "")),
    )
    return PolicyMetadata(
        torque_scale_nm=float(pick("torque_scale_nm", "torque_scale_nm", "--torque-scale-nm")),
        control_period_s=float(pick("control_period_s", "control_period_s", "--control-period-s")),
        dbc_sha256=str(dbc_sha).lower(),
        gear_ratios=tuple(float(x) for x in pick("gear_ratios", "gear_ratios", "--gear-ratios")),
        final_drive=float(pick("final_drive", "final_drive", "--final-drive")),
        reward_weights=tuple(
            float(x) for x in pick("reward_weights", "reward_weights", "--reward-weights")
        ),
        reward_set=str(pick("reward_set", "reward_set", "--reward-set")),
        provenance=prov,
        gear_decision_steps=int(run.get("gear_decision_steps", 1)),  # see load_checkpoint
    )


def _print_accuracy(title: str, acc: dict[str, float]) -> None:
    print(f"  {title}")
    for key in ("torque_mean", "torque_std", "gear_logits", "gear_probs"):
        print(
            f"    {key:12s} max abs diff {acc[f'{key}/max_abs_diff']:.3e}   "
            f"mean abs diff {acc[f'{key}/mean_abs_diff']:.3e}"
        )
    print(f"    gear argmax disagreement {acc['gear_argmax/disagreement_rate'] * 100:.3f} %")


def main(argv: list[str] | None = None) -> int:
    """``ecoshift export``: checkpoint -> policy ONNX + manifest (+ optional int8)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    from training.checkpoint import load_checkpoint
    from training.learner import Learner

    try:
        payload = load_checkpoint(args.checkpoint)
        learner = Learner.from_state_dict(payload["learner"])
        run = dict(payload.get("run") or {})
        meta = _resolve(args, run, learner.seed, learner.num_updates, argv)
        report = export_policy(
            learner.actor,
            args.output,
            meta,
            opset=args.opset,
            int8=args.int8,
            parity_states=args.parity_states,
        )
    except (ValueError, RuntimeError, FileNotFoundError) as exc:
        print(f"ecoshift export: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {report.path} ({report.size_bytes} bytes, sha256 {report.sha256})")
    print(f"wrote {report.manifest_path}")
    _print_accuracy(f"onnxruntime vs torch on {report.parity_states} random states", report.parity)
    if report.int8 is not None:
        q = report.int8
        print(f"wrote {q.path} ({q.size_bytes} bytes, sha256 {q.sha256}) and {q.manifest_path}")
        _print_accuracy("int8 vs float32 ONNX", q.accuracy_vs_float)
    if args.c is not None:
        from controller.c_export import CExportError, export_c
        from controller.c_export_cli import check_and_report

        try:
            crep = export_c(report.path, args.c, int8=args.int8)
            print("\n".join(check_and_report(crep, report.path, args.parity_states)))
        except CExportError as exc:
            print(f"ecoshift export: error: {exc}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
