"""The torch actor as a :class:`controller.policy_api.PowertrainPolicy`, for in-process evaluation.

The training loop scores every training cycle with a deterministic run of the *torch* actor
through the same ``plant_sim.rollout.run_policy`` that ``ecoshift evaluate`` uses, so the
learning-curve numbers and the exported file's numbers come from one code path. The action rule
is the exported file's rule (``controller.policy.OnnxPolicy`` without ``--explore``): mean torque
times the torque scale, and the most probable allowed gear command. The ONNX graph matches the
torch actor to 1e-5 (``training.export`` parity check), so the two agree.
"""

from __future__ import annotations

import numpy as np
import torch

from controller.policy_api import VehicleSignals
from training.networks import Actor

__all__ = ["ActorPolicy"]

_GEAR_COMMANDS = np.array([-1, 0, 1], dtype=np.int8)


class ActorPolicy:
    """Deterministic policy from an :class:`~training.networks.Actor` (no gradient, float32)."""

    def __init__(self, actor: Actor, torque_scale_nm: float, name: str = "actor") -> None:
        if not torque_scale_nm > 0:
            raise ValueError(f"torque_scale_nm={torque_scale_nm!r} must be > 0")
        self.actor = actor
        self.torque_scale_nm = float(torque_scale_nm)
        self.name = name

    def reset(self, num_vehicles: int) -> None:
        """Stateless actor: nothing to forget."""

    @torch.no_grad()
    def act(
        self, obs: np.ndarray, gear_mask: np.ndarray, signals: VehicleSignals | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Mean torque (N·m) and most probable allowed gear command in {-1, 0, +1}."""
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        m = torch.as_tensor(np.asarray(gear_mask, dtype=np.float32))
        out = self.actor(o, m)
        torque = np.clip(out.mean.numpy().astype(np.float64), -1.0, 1.0) * self.torque_scale_nm
        gear = _GEAR_COMMANDS[out.gear_logits.argmax(dim=-1).numpy()]
        return torque, gear
