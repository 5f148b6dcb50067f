"""Build small actor policy files with ``onnx.helper`` so controller tests need no torch."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

RTLO = [11.706, 8.20, 6.06, 4.49, 3.32, 2.46, 1.82, 1.35, 1.00, 0.74]


def actor_model(
    seed: int = 0,
    obs_mean=(10.0, 0.0, 0.0, 5.0),
    obs_std=(8.0, 0.5, 0.5, 3.0),
    unbounded_mean: bool = False,
    input_names=("obs", "gear_mask"),
    hold_bias: float = 0.0,
    metadata: dict | None = None,
) -> onnx.ModelProto:
    """A one-layer actor honouring the ecoshift contract (tanh mean, sigmoid std, masked logits)."""
    rng = np.random.default_rng(seed)
    w = rng.normal(0, 0.5, (4, 5)).astype(np.float32)
    b = np.zeros(5, np.float32)
    b[3] = hold_bias
    inits = [
        numpy_helper.from_array(np.asarray(obs_mean, np.float32), "mu"),
        numpy_helper.from_array(np.asarray(obs_std, np.float32), "sigma"),
        numpy_helper.from_array(w, "W"),
        numpy_helper.from_array(b, "B"),
        numpy_helper.from_array(np.array([1], np.int64), "one"),
        numpy_helper.from_array(np.array([2], np.int64), "two"),
        numpy_helper.from_array(np.array([0], np.int64), "zero"),
        numpy_helper.from_array(np.array([5], np.int64), "five"),
        numpy_helper.from_array(np.array([1], np.int64), "axis1"),
        numpy_helper.from_array(np.array(-1e9, np.float32), "neg"),
        numpy_helper.from_array(np.array(0.0, np.float32), "zf"),
        numpy_helper.from_array(np.array(0.05, np.float32), "smin"),
        numpy_helper.from_array(np.array(0.95, np.float32), "sspan"),
        numpy_helper.from_array(np.array(100.0, np.float32), "big"),
    ]
    obs, mask = input_names
    nodes = [
        helper.make_node("Sub", [obs, "mu"], ["c"]),
        helper.make_node("Div", ["c", "sigma"], ["n"]),
        helper.make_node("MatMul", ["n", "W"], ["h0"]),
        helper.make_node("Add", ["h0", "B"], ["h"]),
        helper.make_node("Slice", ["h", "zero", "one", "axis1"], ["m0"]),
        helper.make_node(
            "Mul" if unbounded_mean else "Tanh",
            ["m0", "big"] if unbounded_mean else ["m0"],
            ["torque_mean"],
        ),
        helper.make_node("Slice", ["h", "one", "two", "axis1"], ["s0"]),
        helper.make_node("Sigmoid", ["s0"], ["s1"]),
        helper.make_node("Mul", ["s1", "sspan"], ["s2"]),
        helper.make_node("Add", ["s2", "smin"], ["torque_std"]),
        helper.make_node("Slice", ["h", "two", "five", "axis1"], ["l0"]),
        helper.make_node("Greater", [mask, "zf"], ["allowed"]),
        helper.make_node("Where", ["allowed", "l0", "neg"], ["gear_logits"]),
    ]
    graph = helper.make_graph(
        nodes,
        "tiny_actor",
        [
            helper.make_tensor_value_info(obs, TensorProto.FLOAT, ["N", 4]),
            helper.make_tensor_value_info(mask, TensorProto.FLOAT, ["N", 3]),
        ],
        [
            helper.make_tensor_value_info("torque_mean", TensorProto.FLOAT, ["N", 1]),
            helper.make_tensor_value_info("torque_std", TensorProto.FLOAT, ["N", 1]),
            helper.make_tensor_value_info("gear_logits", TensorProto.FLOAT, ["N", 3]),
        ],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    meta = {
        "format_version": 1,
        "obs_names": ["speed_mps", "accel_mps2", "accel_des_mps2", "gear"],
        "obs_mean": list(obs_mean),
        "obs_std": list(obs_std),
        "torque_scale_nm": 20000.0,
        "control_period_s": 0.1,
        "dbc_sha256": "0" * 64,
        "gear_ratios": RTLO,
        "final_drive": 4.33,
        "reward_weights": [0.65, 0.095, 0.15, 0.1, 0.005],
        "provenance": {"command": "tests/controller/policy_factory.py", "seed": seed},
    }
    meta.update(metadata or {})
    for k, v in meta.items():
        if v is not None:
            model.metadata_props.add(key=f"ecoshift.{k}", value=json.dumps(v))
    return model


def write_policy(path: Path, model: onnx.ModelProto | None = None, **kw) -> Path:
    """Write ``path`` and its manifest; returns the path."""
    model = model or actor_model(**kw)
    data = model.SerializeToString()
    path.write_bytes(data)
    manifest = {
        "sha256": hashlib.sha256(data).hexdigest(),
        "size_bytes": len(data),
        "inputs": {"obs": ["N", 4], "gear_mask": ["N", 3]},
        "outputs": {"torque_mean": ["N", 1], "torque_std": ["N", 1], "gear_logits": ["N", 3]},
    }
    path.with_name(path.stem + ".manifest.json").write_text(json.dumps(manifest))
    return path
