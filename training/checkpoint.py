"""Checkpoint files: the learner, optionally the replay, and the run's export metadata.

File layout (``torch.save``; load with ``torch.load(weights_only=True)``, no pickled code)::

    {
      "format": "ecoshift.checkpoint/1",
      "learner": Learner.state_dict(),
      "replay":  SequenceReplay.state_dict() with arrays as tensors, or None,
      "run":     dict of plain values the training loop records, or {}
    }

``run`` is free-form for the training loop, but ``ecoshift export`` reads these keys from it as
defaults for its flags (see :mod:`training.export`): ``torque_scale_nm``, ``control_period_s``,
``dbc_sha256``, ``gear_ratios``, ``final_drive``, ``reward_weights``, ``reward_set``,
``command``, ``seed``, ``git_commit``, ``wall_time_s``, ``preset``, ``training_cycles``,
``training_cycle_names``.

Writes are atomic (temporary file + rename), so a crash mid-save leaves the previous file.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from training.learner import Learner
from training.replay import SequenceReplay

__all__ = ["load_checkpoint", "restore_replay", "save_checkpoint"]

FORMAT = "ecoshift.checkpoint/1"


def _replay_to_tensors(state: dict[str, Any]) -> dict[str, Any]:
    out = dict(state)
    out["written"] = torch.from_numpy(state["written"].copy())
    out["data"] = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in state["data"].items()}
    return out


def _replay_from_tensors(state: dict[str, Any]) -> dict[str, Any]:
    out = dict(state)
    out["written"] = state["written"].numpy()
    out["data"] = {k: v.numpy() for k, v in state["data"].items()}
    return out


def save_checkpoint(
    path: str | Path,
    learner: Learner,
    replay: SequenceReplay | None = None,
    run: dict[str, Any] | None = None,
    baseline_replay: SequenceReplay | None = None,
) -> Path:
    """Atomically write a checkpoint to ``path``; returns the path. ``baseline_replay`` is the
    trainer's kept warm-start buffer (stored under ``"baseline_replay"`` when given)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "learner": learner.state_dict(),
        "replay": None if replay is None else _replay_to_tensors(replay.state_dict()),
        "run": dict(run or {}),
    }
    if baseline_replay is not None:
        payload["baseline_replay"] = _replay_to_tensors(baseline_replay.state_dict())
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(payload, tmp)
        mask = os.umask(0o022)  # mkstemp makes 0600 files; give the mode open() would
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


_EXPECTED = (
    "expected a training checkpoint (.pt) written by `ecoshift train`, e.g. runs/rl_a/best.pt"
)


def _is_onnx(path: Path) -> bool:
    try:
        import onnx

        return len(onnx.load_from_string(path.read_bytes()).graph.node) > 0
    except Exception:  # protobuf raises its own types for non-ONNX bytes
        return False


def _not_a_checkpoint(path: Path) -> str:
    """What a file torch cannot read as a checkpoint is, and what was expected. torch's own
    message is not shown: it suggests ``weights_only=False``, which would run pickled code."""
    with open(path, "rb") as f:
        head = f.read(512)
    if not head:
        what = "an empty file"
    elif head.startswith(b"PK\x03\x04"):
        import zipfile

        try:
            with zipfile.ZipFile(path) as z:
                damaged = z.testzip() is not None
        except (zipfile.BadZipFile, OSError, EOFError):
            damaged = True
        what = (
            "a truncated or damaged torch file"
            if damaged
            else "a torch file holding more than tensors and plain values (refused unread)"
        )
    elif path.stat().st_size < 64 << 20 and _is_onnx(path):
        what = "an ONNX policy file, not a checkpoint (export turns a checkpoint into one)"
    elif b"\x00" not in head and all(c in b"\t\n\r" or c >= 32 for c in head):
        what = "a text file"
    else:
        what = "not a torch file (truncated or another format)"
    return f"{what}; {_EXPECTED}"


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint (weights only, CPU). Errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt files
        raise ValueError(f"{path}: {_not_a_checkpoint(path)}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        fmt = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(f"checkpoint {path}: format {fmt!r}, expected {FORMAT!r}")
    run = payload.get("run")
    if run and "loop" in run and "gear_decision_steps" not in run:
        # a training run recorded before the key existed kept the period in its loop settings
        run["gear_decision_steps"] = run["loop"].get("gear_decision_steps", 1)
    return payload


def restore_replay(payload: dict[str, Any], replay: SequenceReplay, key: str = "replay") -> bool:
    """Load the checkpoint's replay ``key`` into ``replay``; False if the checkpoint has none."""
    if payload.get(key) is None:
        return False
    replay.load_state_dict(_replay_from_tensors(payload[key]))
    return True
