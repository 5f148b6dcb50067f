"""Sequence replay for Retrace: per-stream ring buffers, windows that never span two episodes.

Pure numpy (no torch), so the log-based trainer can fill it from decoded CAN logs too.

Layout. The buffer holds ``num_streams`` independent, time-ordered streams (one per simulated
vehicle of the batched env, or one per log segment source). Within a stream, transitions are
contiguous and an episode ends at a transition flagged ``terminal`` or ``truncated``. Each
transition stores its own ``next_obs``/``next_gear_mask`` so the window's bootstrap state
s_{t+1} is available even at an episode end, where the stream's next row is already the
reset observation of the next episode.

Sampling. A window starts at a transition drawn uniformly from everything stored and takes up to
K consecutive transitions, stopping after the first episode end and at the newest stored
transition. Shorter windows are padded to K: padded transitions have ``valid = 0``, zero
reward, zero log mu, a hold command, and their states repeat the bootstrap state (so every
padded state still has an allowed gear and stays finite in every loss). ``terminal`` marks a
true end (no bootstrap, gamma = 0); ``truncated`` marks a time limit or log cut, where the
learner keeps gamma and bootstraps from V(s_{t+1}). A step flagged both is treated as terminal.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

__all__ = ["SequenceBatch", "SequenceReplay", "Transitions", "concat_batches"]

_OBS_DIM = 4
_NUM_GEARS = 3


@dataclass(frozen=True)
class Transitions:
    """N transitions (one per stream for :meth:`SequenceReplay.add`, or T consecutive ones of
    one stream for :meth:`SequenceReplay.add_trajectory`). Arrays with leading axis N."""

    obs: np.ndarray
    """[N, 4] float32 physical observation s_t = [V_e, A_e, A_des, n_g]."""
    gear_mask: np.ndarray
    """[N, 3] float32 allowed gear commands at s_t (down, hold, up), 1 = allowed."""
    torque_norm: np.ndarray
    """[N] float32 torque action as sampled (unclipped), normalised units."""
    gear_cmd: np.ndarray
    """[N] int64 gear command index (0 down, 1 hold, 2 up); must be allowed by gear_mask."""
    reward: np.ndarray
    """[N] float32 reward r_t of eq. (7)."""
    terminal: np.ndarray
    """[N] bool: s_{t+1} is terminal (no bootstrap)."""
    truncated: np.ndarray
    """[N] bool: the episode was cut after this step (time limit / log end); bootstrap."""
    log_mu_c: np.ndarray
    """[N] float32 behaviour log-density of torque_norm at acting time."""
    log_mu_d: np.ndarray
    """[N] float32 behaviour log-probability of gear_cmd at acting time."""
    next_obs: np.ndarray
    """[N, 4] float32 observation s_{t+1}."""
    next_gear_mask: np.ndarray
    """[N, 3] float32 allowed gear commands at s_{t+1}."""


@dataclass(frozen=True)
class SequenceBatch:
    """B windows of K transitions (K+1 states), numpy. See the module docstring for padding."""

    obs: np.ndarray
    """[B, K+1, 4] float32 states s_0..s_K."""
    gear_mask: np.ndarray
    """[B, K+1, 3] float32."""
    torque_norm: np.ndarray
    """[B, K] float32."""
    gear_cmd: np.ndarray
    """[B, K] int64."""
    reward: np.ndarray
    """[B, K] float32."""
    terminal: np.ndarray
    """[B, K] float32, 1 where s_{t+1} is terminal."""
    truncated: np.ndarray
    """[B, K] float32, 1 where the episode was truncated after step t (informational)."""
    valid: np.ndarray
    """[B, K] float32, 1 for real transitions, 0 for padding."""
    state_valid: np.ndarray
    """[B, K+1] float32, 1 for real states (s_0..s_L for a window of L transitions)."""
    log_mu_c: np.ndarray
    """[B, K] float32."""
    log_mu_d: np.ndarray
    """[B, K] float32."""

    @property
    def num_windows(self) -> int:
        return int(self.reward.shape[0])

    @property
    def window_steps(self) -> int:
        return int(self.reward.shape[1])


def concat_batches(*batches: SequenceBatch) -> SequenceBatch:
    """Windows of several batches (same K) as one batch, in order."""
    return SequenceBatch(
        **{
            f.name: np.concatenate([getattr(b, f.name) for b in batches], axis=0)
            for f in fields(SequenceBatch)
        }
    )


_TRANSITION_SPEC: dict[str, tuple[tuple[int, ...], Any]] = {
    "obs": ((_OBS_DIM,), np.float32),
    "gear_mask": ((_NUM_GEARS,), np.float32),
    "torque_norm": ((), np.float32),
    "gear_cmd": ((), np.int64),
    "reward": ((), np.float32),
    "terminal": ((), np.bool_),
    "truncated": ((), np.bool_),
    "log_mu_c": ((), np.float32),
    "log_mu_d": ((), np.float32),
    "next_obs": ((_OBS_DIM,), np.float32),
    "next_gear_mask": ((_NUM_GEARS,), np.float32),
}


def _first_bad_row(bad: np.ndarray) -> int:
    bad = bad.reshape(bad.shape[0], -1).any(axis=1)
    return int(np.flatnonzero(bad)[0])


def _validate(tr: Transitions, n_expected: int | None, where: str) -> dict[str, np.ndarray]:
    """Coerce dtypes and check shapes and values; errors name the field and the row."""
    out: dict[str, np.ndarray] = {}
    n = None
    for f in fields(Transitions):
        trailing, dtype = _TRANSITION_SPEC[f.name]
        raw = np.asarray(getattr(tr, f.name))
        if n is None:
            n = raw.shape[0] if raw.ndim else -1
        if raw.ndim != 1 + len(trailing) or raw.shape[0] != n or raw.shape[1:] != trailing:
            raise ValueError(
                f"{where}: field {f.name!r} has shape {raw.shape}, expected "
                f"{('N', *trailing)} with the same N as 'obs' ({n})"
            )
        if (
            dtype is np.int64
            and not np.issubdtype(raw.dtype, np.integer)
            and not np.all(np.equal(np.mod(raw, 1), 0))
        ):
            row = _first_bad_row(np.mod(raw, 1) != 0)
            raise ValueError(f"{where}: field 'gear_cmd' row {row} is not an integer")
        out[f.name] = raw.astype(dtype, copy=False)
    assert n is not None
    if n_expected is not None and n != n_expected:
        raise ValueError(f"{where}: got {n} transitions, expected one per stream ({n_expected})")
    for name in ("obs", "next_obs", "torque_norm", "reward", "log_mu_c", "log_mu_d"):
        bad = ~np.isfinite(out[name])
        if bad.any():
            row = _first_bad_row(bad)
            raise ValueError(f"{where}: field {name!r} row {row} is not finite: {out[name][row]}")
    for name in ("gear_mask", "next_gear_mask"):
        m = out[name]
        bad = (m != 0) & (m != 1)
        if bad.any():
            row = _first_bad_row(bad)
            raise ValueError(f"{where}: field {name!r} row {row} must be 0/1, got {m[row]}")
        none = m.sum(axis=1) == 0
        if none.any():
            row = int(np.flatnonzero(none)[0])
            raise ValueError(f"{where}: field {name!r} row {row} allows no gear command")
    g = out["gear_cmd"]
    bad = (g < 0) | (g > 2)
    if bad.any():
        row = _first_bad_row(bad)
        raise ValueError(f"{where}: field 'gear_cmd' row {row} = {g[row]} not in {{0, 1, 2}}")
    forbidden = out["gear_mask"][np.arange(n), g] == 0
    if forbidden.any():
        row = int(np.flatnonzero(forbidden)[0])
        raise ValueError(
            f"{where}: field 'gear_cmd' row {row} = {g[row]} is forbidden by gear_mask "
            f"{out['gear_mask'][row]} (the behaviour policy cannot have chosen it)"
        )
    return out


class SequenceReplay:
    """Uniform replay of K-step windows over ``num_streams`` per-stream ring buffers.

    Args:
      num_streams: independent time-ordered streams (e.g. vehicles of the batched env).
      capacity_transitions: total capacity, split evenly over streams (oldest overwritten).
      window_steps: K, transitions per sampled window (the Retrace horizon).
      seed: seed of the sampling generator.
    """

    def __init__(
        self, num_streams: int, capacity_transitions: int, window_steps: int, seed: int = 0
    ) -> None:
        if num_streams < 1:
            raise ValueError(f"num_streams={num_streams!r} must be >= 1")
        if window_steps < 1:
            raise ValueError(f"window_steps={window_steps!r} must be >= 1")
        cap = capacity_transitions // num_streams
        if cap < window_steps:
            raise ValueError(
                f"capacity_transitions={capacity_transitions!r} gives {cap} per stream for "
                f"{num_streams} streams, fewer than window_steps={window_steps}"
            )
        self.num_streams = int(num_streams)
        self.capacity_per_stream = int(cap)
        self.window_steps = int(window_steps)
        self._rng = np.random.default_rng(seed)
        self._data = {
            name: np.zeros((num_streams, cap, *trailing), dtype=dtype)
            for name, (trailing, dtype) in _TRANSITION_SPEC.items()
        }
        self._written = np.zeros(num_streams, dtype=np.int64)  # total ever written per stream
        self.episodes_terminated = 0
        self.episodes_truncated = 0

    # ------------------------------------------------------------------ writing

    def __len__(self) -> int:
        return int(np.minimum(self._written, self.capacity_per_stream).sum())

    @property
    def transitions_added(self) -> int:
        """All transitions ever added (including overwritten ones)."""
        return int(self._written.sum())

    @property
    def transitions_overwritten(self) -> int:
        return self.transitions_added - len(self)

    def _check_continuity(self, stream: int, obs0: np.ndarray, where: str) -> None:
        """Within an episode, s_t of a new row must equal s_{t+1} of the previous row."""
        n = self._written[stream]
        if n == 0:
            return
        p = (n - 1) % self.capacity_per_stream
        ended = self._data["terminal"][stream, p] or self._data["truncated"][stream, p]
        if not ended and not np.array_equal(self._data["next_obs"][stream, p], obs0):
            raise ValueError(
                f"{where}: stream {stream} continues an episode but obs {obs0.tolist()} != "
                f"previous next_obs {self._data['next_obs'][stream, p].tolist()}; "
                "flag the previous step terminal/truncated, or pass matching observations"
            )

    def _write(self, stream: int, rows: dict[str, np.ndarray]) -> None:
        t = rows["obs"].shape[0]
        n = int(self._written[stream])
        idx = (n + np.arange(t)) % self.capacity_per_stream
        for name, arr in rows.items():
            self._data[name][stream, idx] = arr
        self._written[stream] = n + t

    def _count_episode_ends(self, rows: dict[str, np.ndarray]) -> None:
        self.episodes_terminated += int(rows["terminal"].sum())
        self.episodes_truncated += int((rows["truncated"] & ~rows["terminal"]).sum())

    def add(self, transitions: Transitions) -> None:
        """Append one transition to every stream (row i goes to stream i)."""
        rows = _validate(transitions, self.num_streams, "SequenceReplay.add")
        streams = np.arange(self.num_streams)
        prev = (self._written - 1) % self.capacity_per_stream
        d = self._data
        continuing = (self._written > 0) & ~(
            d["terminal"][streams, prev] | d["truncated"][streams, prev]
        )
        broken = continuing & ~np.all(d["next_obs"][streams, prev] == rows["obs"], axis=1)
        if broken.any():
            s = int(np.flatnonzero(broken)[0])
            self._check_continuity(s, rows["obs"][s], "SequenceReplay.add")
        idx = self._written % self.capacity_per_stream
        for name, arr in rows.items():
            d[name][streams, idx] = arr
        self._written += 1
        self._count_episode_ends(rows)

    def add_trajectory(self, stream: int, transitions: Transitions) -> None:
        """Append T consecutive transitions (axis 0 = time) to one stream."""
        if not 0 <= stream < self.num_streams:
            raise ValueError(f"stream={stream!r} not in [0, {self.num_streams})")
        rows = _validate(transitions, None, f"SequenceReplay.add_trajectory(stream={stream})")
        t = rows["obs"].shape[0]
        if t == 0:
            return
        ended = rows["terminal"][:-1] | rows["truncated"][:-1]
        broken = ~ended & ~np.all(rows["next_obs"][:-1] == rows["obs"][1:], axis=1)
        if broken.any():
            row = int(np.flatnonzero(broken)[0])
            raise ValueError(
                f"SequenceReplay.add_trajectory(stream={stream}): row {row + 1} obs != row "
                f"{row} next_obs inside an episode"
            )
        self._check_continuity(stream, rows["obs"][0], "SequenceReplay.add_trajectory")
        self._count_episode_ends(rows)
        # Only the newest `capacity` rows can survive; writing more would overwrite in-call.
        cap = self.capacity_per_stream
        if t > cap:
            self._written[stream] += t - cap
            rows = {k: v[t - cap :] for k, v in rows.items()}
        self._write(stream, rows)

    # ------------------------------------------------------------------ sampling

    def sample(self, num_windows: int) -> SequenceBatch:
        """Draw ``num_windows`` windows uniformly over stored start transitions."""
        stored = np.minimum(self._written, self.capacity_per_stream)
        total = int(stored.sum())
        if total == 0:
            raise ValueError("SequenceReplay.sample: the buffer is empty")
        if num_windows < 1:
            raise ValueError(f"num_windows={num_windows!r} must be >= 1")
        k = self.window_steps
        cap = self.capacity_per_stream
        flat = self._rng.integers(0, total, size=num_windows)
        bounds = np.cumsum(stored)
        stream = np.searchsorted(bounds, flat, side="right")
        offset_in_stream = flat - (bounds[stream] - stored[stream])
        oldest = self._written[stream] - stored[stream]
        start = oldest + offset_in_stream  # logical index

        logical = start[:, None] + np.arange(k)[None, :]  # [B, K]
        avail = logical < self._written[stream][:, None]
        phys = logical % cap
        sidx = stream[:, None]
        d = self._data
        term = d["terminal"][sidx, phys] & avail
        ends = (term | d["truncated"][sidx, phys]) & avail
        ended_before = (np.cumsum(ends, axis=1) - ends) > 0
        valid = avail & ~ended_before
        length = valid.sum(axis=1)  # >= 1 because the start is always stored
        b = np.arange(num_windows)
        last_phys = phys[b, length - 1]
        boot_obs = d["next_obs"][stream, last_phys]  # [B, 4]
        boot_mask = d["next_gear_mask"][stream, last_phys]

        v3 = valid[:, :, None]
        obs = np.empty((num_windows, k + 1, _OBS_DIM), dtype=np.float32)
        obs[:, :k] = np.where(v3, d["obs"][sidx, phys], boot_obs[:, None, :])
        obs[:, k] = boot_obs
        gmask = np.empty((num_windows, k + 1, _NUM_GEARS), dtype=np.float32)
        gmask[:, :k] = np.where(v3, d["gear_mask"][sidx, phys], boot_mask[:, None, :])
        gmask[:, k] = boot_mask
        state_valid = np.zeros((num_windows, k + 1), dtype=np.float32)
        state_valid[np.arange(k + 1)[None, :] <= length[:, None]] = 1.0

        def take(name: str, fill: float | int, dtype: Any) -> np.ndarray:
            return np.where(valid, d[name][sidx, phys], fill).astype(dtype)

        return SequenceBatch(
            obs=obs,
            gear_mask=gmask,
            torque_norm=take("torque_norm", 0.0, np.float32),
            gear_cmd=take("gear_cmd", 1, np.int64),
            reward=take("reward", 0.0, np.float32),
            terminal=(term & valid).astype(np.float32),
            truncated=(d["truncated"][sidx, phys] & valid & ~term).astype(np.float32),
            valid=valid.astype(np.float32),
            state_valid=state_valid,
            log_mu_c=take("log_mu_c", 0.0, np.float32),
            log_mu_d=take("log_mu_d", 0.0, np.float32),
        )

    # ------------------------------------------------------------------ checkpointing

    def state_dict(self) -> dict[str, Any]:
        """Arrays, write counters and the sampler's RNG state (for exact resume)."""
        return {
            "num_streams": self.num_streams,
            "capacity_per_stream": self.capacity_per_stream,
            "window_steps": self.window_steps,
            "written": self._written.copy(),
            "data": {k: v.copy() for k, v in self._data.items()},
            "rng": self._rng.bit_generator.state,
            "episodes_terminated": self.episodes_terminated,
            "episodes_truncated": self.episodes_truncated,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for key in ("num_streams", "capacity_per_stream", "window_steps"):
            if int(state[key]) != getattr(self, key):
                raise ValueError(
                    f"SequenceReplay.load_state_dict: {key}={state[key]} in the checkpoint, "
                    f"{getattr(self, key)} in this buffer"
                )
        for k in self._data:
            self._data[k][...] = state["data"][k]
        self._written[...] = state["written"]
        self._rng.bit_generator.state = state["rng"]
        self.episodes_terminated = int(state["episodes_terminated"])
        self.episodes_truncated = int(state["episodes_truncated"])
