"""The actor of a policy file as plain float32 arrays, read from its ONNX graph (no torch).

``controller.c_export`` renders these arrays as C; anything that is not the graph
``training/export.py`` writes is refused with the node that did not fit.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class CExportError(ValueError):
    """The policy file cannot be turned into C; the message names the file and the reason."""


@dataclass(frozen=True)
class ActorWeights:
    """The actor as plain arrays, read from a policy file (float32 throughout)."""

    source: Path
    sha256: str
    obs_mean: np.ndarray  # [obs_dim]
    obs_std: np.ndarray  # [obs_dim]
    layers: tuple[tuple[np.ndarray, np.ndarray], ...]  # trunk: (W [in, out], b [out]), ELU after
    elu_alpha: tuple[float, ...]
    torque_w: np.ndarray  # [hidden, 2]
    torque_b: np.ndarray  # [2]
    gear_w: np.ndarray  # [hidden, 3]
    gear_b: np.ndarray  # [3]
    std_scale: float
    std_floor: float
    masked_logit: float
    metadata: dict = field(default_factory=dict)

    @property
    def obs_dim(self) -> int:
        return int(self.obs_mean.shape[0])

    @property
    def hidden(self) -> tuple[int, ...]:
        return tuple(int(w.shape[1]) for w, _ in self.layers)

    @property
    def torque_scale_nm(self) -> float:
        return float(self.metadata["torque_scale_nm"])

    @property
    def num_weights(self) -> int:
        n = sum(w.size + b.size for w, b in self.layers)
        return n + self.torque_w.size + self.torque_b.size + self.gear_w.size + self.gear_b.size


def read_actor(policy_path: str | Path) -> ActorWeights:
    """The weights, normalisation and metadata of a policy file's actor graph.

    The graph must be the one ``training/export.py`` writes (Sub/Div normalisation, MatMul+Add
    +Elu trunk, torque head Slice/Tanh/Sigmoid/Mul/Add, gear head Greater/Where mask); anything
    else is refused with the node that did not fit, because C that silently computed a different
    function would be worse than none. The manifest beside the file is checked first (size and
    SHA-256), as the controller checks it.
    """
    import onnx
    from onnx import numpy_helper

    from controller.policy import OnnxPolicy, PolicyError

    path = Path(policy_path)
    try:
        OnnxPolicy._verify_manifest(path)
    except PolicyError as exc:
        raise CExportError(str(exc)) from exc
    data = path.read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    try:
        meta = OnnxPolicy._check_model(path, data)
    except PolicyError as exc:
        raise CExportError(str(exc)) from exc
    model = onnx.load_from_string(data)
    g = model.graph
    init = {t.name: numpy_helper.to_array(t) for t in g.initializer}
    nodes = list(g.node)

    def fail(msg: str) -> CExportError:
        return CExportError(f"{path}: not the ecoshift actor graph: {msg}")

    def const(name: str) -> np.ndarray:
        if name not in init:
            raise fail(f"{name!r} is not a constant")
        return np.asarray(init[name], dtype=np.float32)

    def attr(node, name: str, default: float) -> float:
        for a in node.attribute:
            if a.name == name:
                return float(onnx.helper.get_attribute_value(a))
        return default

    pos = 0

    def take(op: str):
        nonlocal pos
        if pos >= len(nodes):
            raise fail(f"graph ends where a {op} node was expected")
        n = nodes[pos]
        if n.op_type != op:
            raise fail(f"node {pos} ({n.name or n.op_type}) is {n.op_type}, expected {op}")
        pos += 1
        return n

    sub = take("Sub")
    div = take("Div")
    if sub.input[0] != "obs" or div.input[0] != sub.output[0]:
        raise fail("normalisation is not (obs - mean) / std")
    mean, std = const(sub.input[1]), const(div.input[1])
    h = div.output[0]
    layers, alphas = [], []
    while pos < len(nodes) and nodes[pos].op_type == "MatMul":
        mm = nodes[pos]
        if pos + 2 < len(nodes) and nodes[pos + 2].op_type == "Elu":
            if mm.input[0] != h:
                raise fail(f"{mm.name} does not read {h}")
            take("MatMul")
            add = take("Add")
            elu = take("Elu")
            if add.input[0] != mm.output[0] or elu.input[0] != add.output[0]:
                raise fail(f"trunk layer at {mm.name} is not MatMul -> Add -> Elu")
            layers.append((const(mm.input[1]), const(add.input[1])))
            alphas.append(attr(elu, "alpha", 1.0))
            h = elu.output[0]
        else:
            break
    if not layers:
        raise fail("no MatMul/Add/Elu trunk")
    # torque head
    mm = take("MatMul")
    add = take("Add")
    sl0, sl1 = take("Slice"), take("Slice")
    tanh, sig, mul, add2 = take("Tanh"), take("Sigmoid"), take("Mul"), take("Add")
    if mm.input[0] != h or add.input[0] != mm.output[0]:
        raise fail("torque head does not read the trunk")
    for s, (lo, hi) in ((sl0, (0, 1)), (sl1, (1, 2))):
        got = (int(init[s.input[1]][0]), int(init[s.input[2]][0]), int(init[s.input[3]][0]))
        if got != (lo, hi, 1):
            raise fail(f"{s.name} slices {got}, expected columns [{lo}, {hi}) of axis 1")
    if tanh.input[0] != sl0.output[0] or tanh.output[0] != "torque_mean":
        raise fail("torque_mean is not tanh of head column 0")
    if sig.input[0] != sl1.output[0] or mul.input[0] != sig.output[0]:
        raise fail("torque_std is not an affine map of sigmoid(head column 1)")
    if add2.input[0] != mul.output[0] or add2.output[0] != "torque_std":
        raise fail("torque_std is not std_floor + std_scale * sigmoid(.)")
    torque_w, torque_b = const(mm.input[1]), const(add.input[1])
    std_scale, std_floor = float(const(mul.input[1])), float(const(add2.input[1]))
    # gear head
    mm = take("MatMul")
    add = take("Add")
    gt, where = take("Greater"), take("Where")
    if mm.input[0] != h or add.input[0] != mm.output[0]:
        raise fail("gear head does not read the trunk")
    if gt.input[0] != "gear_mask" or abs(float(const(gt.input[1])) - 0.5) > 1e-7:
        raise fail("gear mask is not gear_mask > 0.5")
    if where.input[0] != gt.output[0] or where.input[1] != add.output[0]:
        raise fail("gear_logits is not Where(allowed, logits, masked)")
    if where.output[0] != "gear_logits":
        raise fail("last node does not write gear_logits")
    masked = float(const(where.input[2]))
    if pos != len(nodes):
        raise fail(f"{len(nodes) - pos} unexpected nodes after gear_logits")
    gear_w, gear_b = const(mm.input[1]), const(add.input[1])

    dims = [mean.shape[0]]
    for w, b in layers:
        if w.ndim != 2 or w.shape[0] != dims[-1] or b.shape != (w.shape[1],):
            raise fail(f"layer shapes {w.shape} / {b.shape} do not chain from {dims[-1]}")
        dims.append(w.shape[1])
    if torque_w.shape != (dims[-1], 2) or gear_w.shape != (dims[-1], 3):
        raise fail(f"head shapes {torque_w.shape}, {gear_w.shape} do not fit hidden {dims[-1]}")
    arrays = [mean, std, torque_w, torque_b, gear_w, gear_b, *(a for wb in layers for a in wb)]
    if not all(np.all(np.isfinite(a)) for a in arrays):
        raise fail("a weight is not finite")
    if np.any(std <= 0):
        raise fail("obs_std has an entry <= 0")
    return ActorWeights(
        source=path,
        sha256=sha,
        obs_mean=mean,
        obs_std=std,
        layers=tuple(layers),
        elu_alpha=tuple(alphas),
        torque_w=torque_w,
        torque_b=torque_b,
        gear_w=gear_w,
        gear_b=gear_b,
        std_scale=std_scale,
        std_floor=std_floor,
        masked_logit=masked,
        metadata=meta,
    )
