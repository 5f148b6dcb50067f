"""Actor and critic networks for the hybrid torque + gear-command policy.

Conventions shared with the replay, the losses and the ONNX export:

- Observations are PHYSICAL: ``[V_e m/s, A_e m/s^2, A_des m/s^2, n_g gear number 1..10]``
  (:data:`OBS_NAMES`). Each module holds the normalisation constants as buffers, so the same
  numbers travel into checkpoints and into the exported ONNX graph.
- Torque is in normalised units, nominally [-1, 1]; the physical wheel torque is
  ``clip(torque_norm, -1, 1) * torque_scale_nm``. The Gaussian's samples are kept unclipped in
  the replay (so their log-densities are exact); the critic clips its torque input, because the
  vehicle only ever sees the clipped torque.
- The gear command is an index ``0 = down, 1 = hold, 2 = up`` (u_g = index - 1). ``gear_mask``
  is float ``[B, 3]`` with 1 where the command is allowed. Masked logits are set to the finite
  :data:`MASKED_LOGIT`, so their probability is exactly 0 in float32 and every product with a
  zero probability stays finite (no ``0 * -inf``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import nn

__all__ = [
    "GEAR_DOWN",
    "GEAR_HOLD",
    "GEAR_UP",
    "MASKED_LOGIT",
    "NUM_GEAR_COMMANDS",
    "OBS_DIM",
    "OBS_NAMES",
    "Actor",
    "ActorOutput",
    "Critic",
    "ObsNormaliser",
    "mask_gear_logits",
    "obs_stats_from_samples",
]

OBS_NAMES: tuple[str, ...] = ("speed_mps", "accel_mps2", "accel_des_mps2", "gear")
"""Observation layout s = [V_e, A_e, A_des, n_g] (paper Sec. II), physical units."""
OBS_DIM = len(OBS_NAMES)
NUM_GEAR_COMMANDS = 3
GEAR_DOWN, GEAR_HOLD, GEAR_UP = 0, 1, 2
MASKED_LOGIT = -1e9
"""Logit of a forbidden gear command: large, negative, finite (also the ONNX contract)."""


def obs_stats_from_samples(
    obs: np.ndarray, std_floor: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std per observation column from samples ``[N, 4]`` (e.g. a baseline rollout).

    The std is floored at ``std_floor`` so a constant column (a flat cycle's A_des) does not
    divide by zero. Non-finite samples are an error naming the first bad row.
    """
    obs = np.asarray(obs, dtype=np.float64)
    if obs.ndim != 2 or obs.shape[1] != OBS_DIM or obs.shape[0] < 1:
        raise ValueError(f"obs must have shape [N>=1, {OBS_DIM}], got {obs.shape}")
    bad = ~np.isfinite(obs).all(axis=1)
    if bad.any():
        raise ValueError(f"obs row {int(np.flatnonzero(bad)[0])} is not finite: {obs[bad][0]}")
    return obs.mean(axis=0), np.maximum(obs.std(axis=0), std_floor)


class ObsNormaliser(nn.Module):
    """(obs - mean) / std with constant buffers (saved in state_dict, exported to ONNX).

    Constants rather than a running estimate: the critic's input distribution must not drift
    under it, and the controller must apply exactly the numbers the policy was trained with.
    """

    def __init__(self, mean: np.ndarray | torch.Tensor, std: np.ndarray | torch.Tensor) -> None:
        super().__init__()
        mean_t = torch.as_tensor(np.asarray(mean, dtype=np.float32))
        std_t = torch.as_tensor(np.asarray(std, dtype=np.float32))
        if mean_t.shape != (OBS_DIM,) or std_t.shape != (OBS_DIM,):
            raise ValueError(
                f"obs_mean/obs_std must have shape ({OBS_DIM},), "
                f"got {tuple(mean_t.shape)} / {tuple(std_t.shape)}"
            )
        if not torch.isfinite(mean_t).all():
            raise ValueError(f"obs_mean must be finite, got {mean_t.tolist()}")
        if not (torch.isfinite(std_t).all() and (std_t > 0).all()):
            raise ValueError(f"obs_std must be finite and > 0, got {std_t.tolist()}")
        self.register_buffer("mean", mean_t.clone())
        self.register_buffer("std", std_t.clone())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.mean) / self.std


def _mlp(in_dim: int, hidden_sizes: tuple[int, ...]) -> nn.Sequential:
    """Linear+ELU stack, Xavier-uniform weights and zero biases (paper Sec. IV-A)."""
    layers: list[nn.Module] = []
    for h in hidden_sizes:
        lin = nn.Linear(in_dim, h)
        nn.init.xavier_uniform_(lin.weight)
        nn.init.zeros_(lin.bias)
        layers += [lin, nn.ELU()]
        in_dim = h
    return nn.Sequential(*layers)


def mask_gear_logits(logits: torch.Tensor, gear_mask: torch.Tensor) -> torch.Tensor:
    """Replace forbidden entries (mask <= 0.5) by :data:`MASKED_LOGIT`. Shapes ``[..., 3]``."""
    return torch.where(gear_mask > 0.5, logits, torch.full_like(logits, MASKED_LOGIT))


class ActorOutput(NamedTuple):
    """Distribution parameters of pi(a|s) = N(u; mean, std) * Cat(d; softmax(gear_logits))."""

    mean: torch.Tensor
    """[B] torque mean, normalised units, tanh-bounded."""
    std: torch.Tensor
    """[B] torque std, normalised units, in [std_min, 1]."""
    gear_logits: torch.Tensor
    """[B, 3] masked logits (forbidden entries = MASKED_LOGIT)."""


class Actor(nn.Module):
    """Shared trunk (Xavier, ELU) with a Gaussian torque head and a masked 3-way gear head.

    Forward: ``obs [B, 4]`` physical, ``gear_mask [B, 3]`` -> :class:`ActorOutput`.
    """

    def __init__(
        self,
        obs_mean: np.ndarray | torch.Tensor,
        obs_std: np.ndarray | torch.Tensor,
        hidden_sizes: tuple[int, ...] = (256, 256, 256),
        std_min: float = 1e-2,
        hold_logit_init: float = 0.0,
    ) -> None:
        super().__init__()
        if not 0.0 < std_min < 1.0:
            raise ValueError(f"std_min={std_min!r} must be in (0, 1)")
        self.std_min = float(std_min)
        self.normaliser = ObsNormaliser(obs_mean, obs_std)
        self.trunk = _mlp(OBS_DIM, tuple(hidden_sizes))
        width = hidden_sizes[-1]
        self.torque_head = nn.Linear(width, 2)  # [mean pre-tanh, std pre-sigmoid]
        self.gear_head = nn.Linear(width, NUM_GEAR_COMMANDS)
        for head in (self.torque_head, self.gear_head):
            nn.init.xavier_uniform_(head.weight)
            nn.init.zeros_(head.bias)
        with torch.no_grad():
            self.gear_head.bias[GEAR_HOLD] = float(hold_logit_init)

    def forward(self, obs: torch.Tensor, gear_mask: torch.Tensor) -> ActorOutput:
        h = self.trunk(self.normaliser(obs))
        t = self.torque_head(h)
        mean = torch.tanh(t[..., 0])
        std = self.std_min + (1.0 - self.std_min) * torch.sigmoid(t[..., 1])
        logits = mask_gear_logits(self.gear_head(h), gear_mask)
        return ActorOutput(mean=mean, std=std, gear_logits=logits)


class Critic(nn.Module):
    """Q(s, m, T_t, u_g): 3x256 ELU MLP on [normalised obs, gear mask, clip(torque_norm),
    one-hot gear cmd].

    ``forward(obs [..., 4], torque_norm [...], gear_cmd [...] int64, gear_mask [..., 3])
    -> q [...]``. The gear mask is an input because it is part of the state: with a gear
    decision period, holding in a forced-hold state costs nothing, while holding in a decision
    state locks the gear for a whole period. Without the mask Q(hold) averages the two (92 % of
    states are forced holds at a 1 s period), which halves the advantage of a shift.
    :meth:`q_all_gears` scores M torque samples x all 3 gear commands per state without
    materialising the concatenated input (the first layer is split into its obs+mask, torque
    and gear columns), which is the E-step's hot path.
    """

    def __init__(
        self,
        obs_mean: np.ndarray | torch.Tensor,
        obs_std: np.ndarray | torch.Tensor,
        hidden_sizes: tuple[int, ...] = (256, 256, 256),
        value_init: float = 0.0,
    ) -> None:
        super().__init__()
        self.normaliser = ObsNormaliser(obs_mean, obs_std)
        self.body = _mlp(OBS_DIM + NUM_GEAR_COMMANDS + 1 + NUM_GEAR_COMMANDS, tuple(hidden_sizes))
        self.out = nn.Linear(hidden_sizes[-1], 1)
        nn.init.xavier_uniform_(self.out.weight)
        nn.init.constant_(self.out.bias, float(value_init))

    def set_value_offset(self, value: float) -> None:
        """Set the output bias, e.g. to r_mean / (1 - gamma) of the warm-start data.

        Rewards are all negative and V ~ -5, while a fresh critic outputs ~0: learning that
        level by bootstrapping takes hundreds of target periods, and until then the critic is
        short-sighted (it sees a shift's 0.5 s interruption, not the minute that follows).
        """
        with torch.no_grad():
            self.out.bias.fill_(float(value))

    def _state_features(self, obs: torch.Tensor, gear_mask: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.normaliser(obs), gear_mask.to(obs.dtype)], dim=-1)

    def forward(
        self,
        obs: torch.Tensor,
        torque_norm: torch.Tensor,
        gear_cmd: torch.Tensor,
        gear_mask: torch.Tensor,
    ) -> torch.Tensor:
        onehot = nn.functional.one_hot(gear_cmd.long(), NUM_GEAR_COMMANDS).to(obs.dtype)
        x = torch.cat(
            [
                self._state_features(obs, gear_mask),
                torque_norm.clamp(-1.0, 1.0).unsqueeze(-1),
                onehot,
            ],
            dim=-1,
        )
        return self.out(self.body(x)).squeeze(-1)

    def q_all_gears(
        self,
        obs: torch.Tensor,
        torque_norm: torch.Tensor,
        gear_mask: torch.Tensor,
        chunk_rows: int = 4096,
    ) -> torch.Tensor:
        """Q for every (torque sample, gear command): ``obs [S, 4]``, ``torque_norm [S, M]``,
        ``gear_mask [S, 3]`` -> ``[S, M, 3]``. Equal to calling :meth:`forward` on each pair.

        Rows are processed in chunks of about ``chunk_rows`` (state, sample, gear) triples so
        the 256-wide activations stay in cache; without autograd the activations are applied in
        place. Both measured ~2.5x faster than one flat pass on this 2-core machine.
        """
        first: nn.Linear = self.body[0]  # type: ignore[assignment]
        n_state = OBS_DIM + NUM_GEAR_COMMANDS
        w_obs = first.weight[:, :n_state]
        w_u = first.weight[:, n_state]
        w_g = first.weight[:, n_state + 1 :].T  # [3, H]
        h_obs = self._state_features(obs, gear_mask) @ w_obs.T + first.bias  # [S, H]
        u = torque_norm.clamp(-1.0, 1.0)
        s, m = u.shape
        width = first.out_features
        inplace = not torch.is_grad_enabled()
        per = max(1, chunk_rows // (m * NUM_GEAR_COMMANDS))
        outs = []
        for i in range(0, s, per):
            pre = (
                h_obs[i : i + per, None, None, :]
                + u[i : i + per, :, None, None] * w_u
                + w_g[None, None, :, :]
            )
            h = pre.reshape(-1, width)
            for layer in self.body[1:]:
                if isinstance(layer, nn.ELU):
                    h = nn.functional.elu(h, alpha=layer.alpha, inplace=inplace)
                else:
                    h = layer(h)
            outs.append(self.out(h).reshape(-1, m, NUM_GEAR_COMMANDS))
        return torch.cat(outs, dim=0)
