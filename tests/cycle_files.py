"""Short synthetic drive cycles for tests: idle, accelerate, cruise, brake, idle."""

from __future__ import annotations

from pathlib import Path


def write_trapezoid_cycle(
    path: Path, idle_s: int, accel_s: int, cruise_s: int, brake_s: int, end_idle_s: int,
    cruise_mps: float,
) -> Path:  # fmt: skip
    """A 1 Hz ``time_s,speed_mps`` CSV with a trapezoidal speed trace."""
    t1 = idle_s
    t2 = t1 + accel_s
    t3 = t2 + cruise_s
    t4 = t3 + brake_s
    rows = ["time_s,speed_mps"]
    for t in range(t4 + end_idle_s + 1):
        if t < t1:
            v = 0.0
        elif t < t2:
            v = cruise_mps * (t - t1) / accel_s
        elif t < t3:
            v = cruise_mps
        elif t < t4:
            v = cruise_mps * (t4 - t) / brake_s
        else:
            v = 0.0
        rows.append(f"{t},{v:.6f}")
    path.write_text("\n".join(rows) + "\n")
    return path
