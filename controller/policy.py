"""Load and run a policy file: one ONNX actor plus its SHA-256 manifest, on onnxruntime.

A policy file is refused — and the controller stays passive — unless all of these hold:

1. ``<name>.manifest.json`` exists beside ``<name>.onnx`` and the file's size and SHA-256 match
   it (a truncated or modified file never reaches the parser);
2. the model holds all its weights (no external data) and passes ``onnx.checker``;
3. inputs are ``obs`` float32 [N, 4] and ``gear_mask`` float32 [N, 3], outputs ``torque_mean``
   [N, 1], ``torque_std`` [N, 1] and ``gear_logits`` [N, 3] (the contract of
   ``training/export.py``);
4. the metadata has every key the controller needs (normalisation, torque scale, control period,
   DBC hash, gear ratios, reward weights, provenance);
5. a self-test inference on fixed states gives finite outputs in range, masked gears masked, and
   matches the manifest's golden outputs when the manifest has them.

Session options (documented because they decide latency): one intra-op and one inter-op thread
and sequential execution — the control loop is single-threaded and a thread pool's wake-up
costs more than this network's arithmetic; all graph optimisations on; no memory-pattern
optimisation, which only helps variable shapes.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller.policy_api import VehicleSignals

FORMAT_VERSION = 1
INPUTS = {"obs": 4, "gear_mask": 3}
OUTPUTS = {"torque_mean": 1, "torque_std": 1, "gear_logits": 3}
REQUIRED_METADATA = (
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
    "provenance",
)
GEAR_COMMANDS = (-1, 0, 1)


class PolicyError(RuntimeError):
    """The policy file was refused; the message names the file and the check that failed."""


SHIPPED_POLICIES = ("rl_a", "rl_b", "rl_offline")
"""Policy files that ship with ecoshift (``policies/`` in the repository)."""


def shipped_policy_dir() -> Path:
    """Where the shipped policy files are, wherever the command runs.

    A source checkout has them in ``policies/`` beside the packages; an installed wheel carries
    them as package data of ``controller`` (``controller/policies``, a symlink to
    ``../policies`` in the repository, listed in pyproject.toml's package-data)."""
    here = Path(__file__).resolve().parent
    for d in (here.parent / "policies", here / "policies"):
        if (d / f"{SHIPPED_POLICIES[0]}.onnx").is_file():
            return d
    return here.parent / "policies"


def resolve_policy_path(spec: str | Path) -> Path:
    """The one rule demo, evaluate, report, controller and collect use to find a policy file.

    A path that exists is used as given. Otherwise a shipped policy named as ``rl_a``,
    ``rl_a.onnx`` or ``policies/rl_a.onnx`` is found in :func:`shipped_policy_dir`, so the
    paths the docs give work from any directory. Anything else comes back unchanged, and
    loading it then says that it does not exist."""
    path = Path(spec)
    if path.exists():
        return path
    parts = path.parts
    name = path.name[: -len(".onnx")] if path.suffix == ".onnx" else path.name
    if name in SHIPPED_POLICIES and (
        len(parts) == 1 or (len(parts) == 2 and parts[0] == "policies")
    ):
        shipped = shipped_policy_dir() / f"{name}.onnx"
        if shipped.is_file():
            return shipped
    return path


def check_policy_file(spec: str | Path) -> Path:
    """Resolve ``spec`` and load it once (every check of :class:`OnnxPolicy`); returns the path.

    Commands call this before they start any work, so an unusable file (missing, truncated,
    garbage, no manifest) is one line and exit code 2, never a run scored as if it had worked.
    Raises :class:`PolicyError`."""
    path = resolve_policy_path(spec)
    OnnxPolicy(path)
    return path


def manifest_path(policy_path: Path) -> Path:
    return policy_path.with_name(policy_path.stem + ".manifest.json")


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class PolicyAction:
    """One step's action and the distribution it came from (for the behaviour frames)."""

    torque_norm: np.ndarray  # [N] sent torque, normalised
    wheel_torque_nm: np.ndarray  # [N]
    gear_cmd: np.ndarray  # [N] int8 in {-1, 0, +1}
    torque_mean: np.ndarray  # [N]
    torque_std: np.ndarray  # [N]
    gear_probs: np.ndarray  # [N, 3] (down, hold, up), masked
    log_prob: np.ndarray  # [N] log mu(a|s) of the sent action: Gaussian density x gear prob
    log_prob_gear: np.ndarray  # [N]


def _session(model_bytes: bytes):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.enable_mem_pattern = False
    opts.log_severity_level = 3
    return ort.InferenceSession(model_bytes, sess_options=opts, providers=["CPUExecutionProvider"])


def _check_io(path: Path, model) -> None:
    def dims(vi):
        return [
            d.dim_value if d.HasField("dim_value") else None for d in vi.type.tensor_type.shape.dim
        ]

    from onnx import TensorProto

    for want, got, kind in (
        (INPUTS, model.graph.input, "input"),
        (OUTPUTS, model.graph.output, "output"),
    ):
        by_name = {v.name: v for v in got}
        if set(by_name) != set(want):
            raise PolicyError(f"{path}: {kind}s are {sorted(by_name)}, expected {sorted(want)}")
        for name, width in want.items():
            vi = by_name[name]
            if vi.type.tensor_type.elem_type != TensorProto.FLOAT:
                raise PolicyError(f"{path}: {kind} {name!r} must be float32")
            shape = dims(vi)
            if len(shape) != 2 or shape[1] != width:
                raise PolicyError(
                    f"{path}: {kind} {name!r} has shape {shape}, expected [N, {width}]"
                )


class OnnxPolicy:
    """A verified policy file, callable through the :class:`~controller.policy_api.PowertrainPolicy`
    protocol. ``explore=False`` (default) gives the mean torque and the most probable gear."""

    def __init__(self, path: str | Path, explore: bool = False, seed: int = 0):
        path = Path(path)
        self.path = path
        self.name = path.stem
        self.explore = explore
        self._rng = np.random.default_rng(seed)
        self.manifest = self._verify_manifest(path)
        model_bytes = path.read_bytes()
        self.sha256 = hashlib.sha256(model_bytes).hexdigest()
        if self.sha256 != self.manifest["sha256"]:
            raise PolicyError(f"{path}: changed while loading (SHA-256 mismatch)")
        self.metadata = self._check_model(path, model_bytes)
        self.torque_scale_nm = float(self.metadata["torque_scale_nm"])
        self.control_period_s = float(self.metadata["control_period_s"])
        self.gear_decision_steps = int(self.metadata.get("gear_decision_steps", 1))
        self.gear_ratios = tuple(float(r) for r in self.metadata["gear_ratios"])
        self._open_runtime(model_bytes)
        self._self_test()

    @property
    def policy_id(self) -> int:
        """First 4 bytes of the file's SHA-256 (the EcoStatus policy id)."""
        return int(self.sha256[:8], 16)

    # --- verification ---------------------------------------------------------------------------

    @staticmethod
    def _verify_manifest(path: Path) -> dict:
        if not path.is_file():
            raise PolicyError(f"{path}: no such policy file")
        mpath = manifest_path(path)
        if not mpath.is_file():
            raise PolicyError(
                f"{path}: no manifest {mpath.name} beside it; refusing an unverified file"
            )
        try:
            manifest = json.loads(mpath.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise PolicyError(f"{mpath}: unreadable manifest: {exc}") from exc
        for key in ("sha256", "size_bytes"):
            if key not in manifest:
                raise PolicyError(f"{mpath}: manifest has no {key!r}")
        size = path.stat().st_size
        if size != manifest["size_bytes"]:
            raise PolicyError(
                f"{path}: {size} bytes but the manifest says {manifest['size_bytes']} "
                "(truncated or modified)"
            )
        digest = sha256_file(path)
        if digest != manifest["sha256"]:
            raise PolicyError(
                f"{path}: SHA-256 {digest[:16]}… does not match the manifest (modified file)"
            )
        return manifest

    @staticmethod
    def _check_model(path: Path, model_bytes: bytes) -> dict:
        import onnx

        try:
            model = onnx.load_from_string(model_bytes)
        except Exception as exc:  # protobuf DecodeError and friends
            raise PolicyError(f"{path}: not a valid ONNX file: {exc}") from exc
        for init in model.graph.initializer:
            if init.data_location == onnx.TensorProto.EXTERNAL:
                raise PolicyError(
                    f"{path}: tensor {init.name!r} uses external data; a policy is one file"
                )
        try:
            onnx.checker.check_model(model, full_check=True)
        except Exception as exc:
            raise PolicyError(f"{path}: onnx.checker refused the model: {exc}") from exc
        _check_io(path, model)
        meta = {}
        for p in model.metadata_props:
            if p.key.startswith("ecoshift."):
                try:
                    meta[p.key[len("ecoshift.") :]] = json.loads(p.value)
                except json.JSONDecodeError as exc:
                    raise PolicyError(f"{path}: metadata {p.key} is not JSON: {exc}") from exc
        missing = [k for k in REQUIRED_METADATA if k not in meta]
        if missing:
            raise PolicyError(
                f"{path}: metadata lacks {', '.join('ecoshift.' + k for k in missing)}"
            )
        if int(meta["format_version"]) != FORMAT_VERSION:
            raise PolicyError(
                f"{path}: format_version {meta['format_version']}, "
                f"this controller reads {FORMAT_VERSION}"
            )
        if not (float(meta["torque_scale_nm"]) > 0 and float(meta["control_period_s"]) > 0):
            raise PolicyError(f"{path}: torque_scale_nm and control_period_s must be positive")
        k = meta.get("gear_decision_steps", 1)
        if not (isinstance(k, int) and not isinstance(k, bool) and k >= 1):
            raise PolicyError(f"{path}: metadata gear_decision_steps={k!r} must be an int >= 1")
        return meta

    def _self_test(self) -> None:
        obs = np.array(
            [[0.0, 0.0, 0.5, 1], [8.0, 0.3, 0.2, 5], [20.0, -0.5, -1.0, 9], [25.0, 0.0, 0.0, 10]],
            dtype=np.float32,
        )
        mask = np.array([[0, 1, 1], [1, 1, 1], [1, 1, 1], [1, 1, 0]], dtype=np.float32)
        mean, std, logits = self._run(obs, mask)
        ok = (
            np.all(np.isfinite(mean))
            and np.all(np.isfinite(std))
            and np.all(np.abs(mean) <= 1.0 + 1e-6)
            and np.all((std > 0) & (std <= 1.0 + 1e-6))
            and logits[0, 0] < -1e8
            and logits[3, 2] < -1e8
            and np.all(np.isfinite(logits))
        )
        if not ok:
            raise PolicyError(f"{self.path}: self-test inference gave out-of-contract outputs")
        golden = self.manifest.get("selftest")
        if golden:
            gm, gs, gl = self._run(
                np.asarray(golden["obs"], np.float32), np.asarray(golden["gear_mask"], np.float32)
            )
            for got, key in ((gm, "torque_mean"), (gs, "torque_std"), (gl, "gear_logits")):
                if not np.allclose(got, np.asarray(golden[key], np.float32), atol=1e-4, rtol=0):
                    raise PolicyError(
                        f"{self.path}: self-test {key} differs from the manifest's golden output"
                    )

    # --- inference ------------------------------------------------------------------------------

    runtime = "onnxruntime"
    """What runs the actor: onnxruntime here, the generated C in ``c_runtime.CPolicy``."""

    def _open_runtime(self, model_bytes: bytes) -> None:
        """Start what runs the actor (a subclass may run the same graph elsewhere)."""
        try:
            self._sess = _session(model_bytes)
        except Exception as exc:  # onnxruntime raises its own exception types
            raise PolicyError(f"{self.path}: onnxruntime cannot load the model: {exc}") from exc
        self._bind_single()

    def _bind_single(self) -> None:
        """Pre-bound buffers for the one-vehicle hot path: inputs are copied into fixed arrays
        and outputs land in fixed arrays (onnxruntime IOBinding), which saves ~5 us per call
        over ``InferenceSession.run``."""
        import onnxruntime as ort

        self._obs1 = np.zeros((1, 4), np.float32)
        self._mask1 = np.zeros((1, 3), np.float32)
        self._out1 = {
            "torque_mean": np.zeros((1, 1), np.float32),
            "torque_std": np.zeros((1, 1), np.float32),
            "gear_logits": np.zeros((1, 3), np.float32),
        }
        io = self._sess.io_binding()
        io.bind_cpu_input("obs", self._obs1)
        io.bind_cpu_input("gear_mask", self._mask1)
        for name, arr in self._out1.items():
            io.bind_ortvalue_output(name, ort.OrtValue.ortvalue_from_numpy(arr))
        self._io1 = io

    def _run(self, obs: np.ndarray, mask: np.ndarray):
        if obs.shape[0] == 1:
            self._obs1[...] = obs
            self._mask1[...] = mask
            self._sess.run_with_iobinding(self._io1)
            o = self._out1
            return (
                o["torque_mean"][:, 0].copy(),
                o["torque_std"][:, 0].copy(),
                o["gear_logits"].copy(),
            )
        mean, std, logits = self._sess.run(None, {"obs": obs, "gear_mask": mask})
        return mean[:, 0], std[:, 0], logits

    def reset(self, num_vehicles: int) -> None:  # stateless actor
        pass

    def act_full(self, obs: np.ndarray, gear_mask: np.ndarray) -> PolicyAction:
        """One inference; samples when ``explore`` is set, else mean torque and argmax gear."""
        obs32 = np.ascontiguousarray(obs, dtype=np.float32)
        mask32 = np.ascontiguousarray(gear_mask, dtype=np.float32)
        mean, std, logits = self._run(obs32, mask32)
        z = logits - logits.max(axis=1, keepdims=True)
        probs = np.exp(z)
        probs /= probs.sum(axis=1, keepdims=True)
        if self.explore:
            torque = np.clip(mean + std * self._rng.standard_normal(mean.shape), -1.0, 1.0)
            u = self._rng.random(len(probs))[:, None]
            idx = (probs.cumsum(axis=1) < u).sum(axis=1).clip(0, 2)
        else:
            torque = mean.astype(np.float64)
            idx = probs.argmax(axis=1)
        idx = np.where(mask32[np.arange(len(idx)), idx] > 0, idx, 1)  # never a masked shift
        p_gear = probs[np.arange(len(idx)), idx]
        log_gauss = -0.5 * ((torque - mean) / std) ** 2 - np.log(std) - 0.5 * math.log(2 * math.pi)
        log_gear = np.log(np.maximum(p_gear, 1e-30))
        return PolicyAction(
            torque_norm=np.asarray(torque, np.float64),
            wheel_torque_nm=np.asarray(torque, np.float64) * self.torque_scale_nm,
            gear_cmd=np.asarray(GEAR_COMMANDS, np.int8)[idx],
            torque_mean=mean.astype(np.float64),
            torque_std=std.astype(np.float64),
            gear_probs=probs.astype(np.float64),
            log_prob=(log_gauss + log_gear).astype(np.float64),
            log_prob_gear=log_gear.astype(np.float64),
        )

    def act(
        self, obs: np.ndarray, gear_mask: np.ndarray, signals: VehicleSignals | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        a = self.act_full(obs, gear_mask)
        return a.wheel_torque_nm, a.gear_cmd
