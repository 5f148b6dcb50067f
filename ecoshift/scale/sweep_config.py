"""What a sweep trains: trials of ``ecoshift train`` flags from a TOML/YAML file and/or flags.

A sweep file (``.toml``, ``.yaml`` or ``.yml``)::

    [train]                 # flags every trial gets (ecoshift train's, without the dashes)
    preset = "cpu"
    cycles = 10
    gear-decision-steps = 10

    [grid]                  # the cartesian product of these lists
    seed = [1, 2, 3]
    reward = ["A", "B"]
    cycle = ["ftp_hudds", "ftp_hudds+wltc3"]   # cycle mixes: train's 'a+b' syntax

    [[trials]]              # and/or explicit trials, each a table of flags
    seed = 7
    reward = "B"
    gear-explore = 0.1

On the command line ``--set KEY=VALUE`` adds to ``[train]`` and ``--grid KEY=V1,V2,...`` to
``[grid]`` (flags win over the file). A value ``true`` is a bare switch (``--no-progress``
style), ``false`` leaves it out. ``out``, ``threads``, ``resume`` and ``no-progress`` belong to
the sweep (each trial gets its own run directory and ``--threads`` = CPUs per trial).

Each trial is named from the flags that vary between trials plus a hash of all its flags, so
the same trial keeps the same run directory when the file is edited and the sweep resumed.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

RESERVED = ("out", "threads", "resume", "no-progress")
"""Train flags the sweep sets itself."""


class SweepConfigError(ValueError):
    """A sweep file or flag is malformed (the message names the file or flag)."""


@dataclass(frozen=True)
class Trial:
    """One training run of the sweep."""

    name: str
    flags: dict[str, Any]
    """Flag name (without dashes) -> value, in a fixed order."""

    def train_argv(self) -> list[str]:
        """``ecoshift train`` arguments for these flags (without ``--out`` / ``--threads``)."""
        return flags_to_argv(self.flags)


def flags_to_argv(flags: dict[str, Any]) -> list[str]:
    argv: list[str] = []
    for key, value in flags.items():
        if value is False or value is None:
            continue
        argv.append(f"--{key}")
        if value is not True:
            argv.append(str(value))
    return argv


def _norm_key(key: str, where: str) -> str:
    k = str(key).strip().lstrip("-").replace("_", "-")
    if not re.fullmatch(r"[a-z][a-z0-9-]*", k):
        raise SweepConfigError(f"{where}: {key!r} is not a train flag name")
    if k in RESERVED:
        raise SweepConfigError(f"{where}: --{k} is set by the sweep itself, not per trial")
    return k


def _scalar(value: Any, where: str) -> Any:
    if isinstance(value, (str, int, float, bool)):
        return value
    raise SweepConfigError(f"{where}: {value!r} is not a string, number or boolean")


def _parse_value(text: str) -> Any:
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text.strip()


def load_file(path: Path) -> dict[str, Any]:
    """The sweep file as a dict with keys ``train``, ``grid``, ``trials`` (all optional)."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SweepConfigError(f"{path}: cannot read sweep file ({exc.strerror})") from None
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            try:
                import tomllib
            except ModuleNotFoundError:  # Python 3.10
                import tomli as tomllib

            doc = tomllib.loads(text)
        elif suffix in (".yaml", ".yml"):
            import yaml

            doc = yaml.safe_load(text) or {}
        else:
            raise SweepConfigError(f"{path}: sweep files are .toml, .yaml or .yml")
    except SweepConfigError:
        raise
    except Exception as exc:  # tomllib.TOMLDecodeError, yaml.YAMLError: name the file
        raise SweepConfigError(f"{path}: not valid {suffix[1:].upper()}: {exc}") from None
    if not isinstance(doc, dict):
        raise SweepConfigError(f"{path}: the top level must be a table/mapping")
    unknown = sorted(set(doc) - {"train", "grid", "trials"})
    if unknown:
        raise SweepConfigError(f"{path}: unknown sections {unknown} (train, grid, trials)")
    return doc


def build_trials(
    doc: dict[str, Any] | None = None,
    set_flags: list[str] | None = None,
    grid_flags: list[str] | None = None,
    where: str = "sweep",
) -> list[Trial]:
    """Trials from a loaded sweep file and ``--set`` / ``--grid`` flags."""
    doc = doc or {}
    base: dict[str, Any] = {}
    for k, v in (doc.get("train") or {}).items():
        base[_norm_key(k, f"{where} [train]")] = _scalar(v, f"{where} [train] {k}")
    grid: dict[str, list[Any]] = {}
    for k, values in (doc.get("grid") or {}).items():
        key = _norm_key(k, f"{where} [grid]")
        if not isinstance(values, list) or not values:
            raise SweepConfigError(f"{where} [grid] {k}: needs a non-empty list of values")
        grid[key] = [_scalar(v, f"{where} [grid] {k}") for v in values]
    for item in set_flags or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise SweepConfigError(f"--set {item!r}: use KEY=VALUE")
        base[_norm_key(key, f"--set {item}")] = _parse_value(value)
    for item in grid_flags or []:
        key, sep, values = item.partition("=")
        if not sep or not values:
            raise SweepConfigError(f"--grid {item!r}: use KEY=V1,V2,...")
        grid[_norm_key(key, f"--grid {item}")] = [_parse_value(v) for v in values.split(",")]
    combos: list[dict[str, Any]] = []
    if grid or not doc.get("trials"):
        keys = list(grid)
        for values in itertools.product(*(grid[k] for k in keys)):
            combos.append({**base, **dict(zip(keys, values))})
    explicit = doc.get("trials") or []
    if not isinstance(explicit, list):
        raise SweepConfigError(f"{where} [[trials]]: must be a list of tables")
    for i, t in enumerate(explicit):
        if not isinstance(t, dict):
            raise SweepConfigError(f"{where} trials[{i}]: must be a table of flags")
        flags = dict(base)
        for k, v in t.items():
            flags[_norm_key(k, f"{where} trials[{i}]")] = _scalar(v, f"{where} trials[{i}] {k}")
        combos.append(flags)
    return name_trials(combos)


def _short(value: Any) -> str:
    """A value as it appears in a trial name: a file path by its stem."""
    text = str(value)
    return Path(text).stem if "/" in text or "\\" in text else text


def name_trials(combos: list[dict[str, Any]]) -> list[Trial]:
    """Stable, readable, unique names: the varying flags' values + a hash of all flags."""
    keys = sorted({k for c in combos for k in c})
    varying = [k for k in keys if len({json.dumps(c.get(k)) for c in combos}) > 1]
    trials: list[Trial] = []
    seen: set[str] = set()
    for combo in combos:
        flags = {k: combo[k] for k in sorted(combo)}
        digest = hashlib.sha256(json.dumps(flags, sort_keys=True).encode()).hexdigest()[:8]
        label = "_".join(f"{k}-{_short(combo.get(k))}" for k in varying if k in combo)
        label = re.sub(r"[^A-Za-z0-9.+=-]+", "-", label)[:80]
        name = f"{label}_{digest}" if label else digest
        if name in seen:  # the same flags twice: one trial
            continue
        seen.add(name)
        trials.append(Trial(name, flags))
    if not trials:
        raise SweepConfigError("the sweep has no trials")
    return trials
