"""Plant simulator speed: vehicle-steps/s for N = 1 and N = 1024, and the baseline per cycle.

    python bench/plant_bench.py                  # everything (~1-2 min)
    python bench/plant_bench.py --no-cycles      # only the throughput figures
    python bench/plant_bench.py --json out.json  # also write the figures with machine details

A *control step* is one environment step: one policy decision and 0.1 s of simulated time, made
of 10 *physics steps* of 10 ms (the defaults of ``PlantParams``). Every figure is given in
control steps per second; physics steps per second are 10x that.

Measured, each after a warm-up that excludes the JIT compile:

* ``VecPlantEnv.step`` — the full training API: action checks, wheel-torque split, physics,
  driver, reward, observation, mask and the returned copies. Actions are random torques with
  occasional shift requests (some infeasible), drawn before timing.
* the compiled kernel alone (what ``step`` spends outside Python);
* ``SingleVehiclePlant.step`` — the CAN node's API, with explicit actuator commands and with none
  (the plant then also runs its own baseline every step);
* anchor, in the same run: a plain-numpy batched integration of eq. (8) for a point mass (no
  engine, gearbox, driver or reward), 10 physics steps per control step. It shows what numpy
  alone does on this machine right now; the ratio puts the kernel's figures in context when the
  machine is loaded.

Targets (issue 3): >= 50k control steps/s for one vehicle, >= 2M vehicle control steps/s at
N = 1024. Then the baseline's wall time on every shipped cycle, as a real-time factor.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numba
import numpy as np

from controller.baseline import BaselineController
from plant_sim.cycles import shipped_cycle_names
from plant_sim.env import VecPlantEnv
from plant_sim.rollout import run_policy
from plant_sim.vehicle import ActuatorCommand, GearRequest, SingleVehiclePlant

SUBSTEPS = 10
TARGET_SINGLE = 50_000.0
TARGET_BATCH = 2_000_000.0


def _actions(n: int, count: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        torque = rng.uniform(-8000.0, 20000.0, n)
        gear = np.where(rng.random(n) < 0.05, rng.integers(-1, 2, n), 0).astype(np.int64)
        out.append((torque, gear))
    return out


def _rate(step, n: int, seconds: float, batch: int) -> float:
    """Best of repeated timing windows, vehicle control steps per second."""
    best = 0.0
    deadline = time.perf_counter() + seconds
    while True:
        t0 = time.perf_counter()
        for _ in range(batch):
            step()
        dt = time.perf_counter() - t0
        best = max(best, batch * n / dt)
        if time.perf_counter() > deadline:
            return best


def bench_env(n: int, seconds: float, parallel: bool = False) -> float:
    env = VecPlantEnv(n, "ftp_hudds", terminate_on_collision=False, parallel=parallel)
    env.reset(seed=0)
    acts = _actions(n, 256)
    k = [0]

    def step():
        env.step(acts[k[0] & 255])
        k[0] += 1

    for _ in range(50):
        step()
    return _rate(step, n, seconds, 2000 if n == 1 else 20)


def bench_kernel(n: int, seconds: float, parallel: bool = False) -> float:
    from plant_sim.dynamics import env_step_kernel, env_step_kernel_parallel

    env = VecPlantEnv(n, "ftp_hudds", terminate_on_collision=False)
    env.reset(seed=0)
    m = env.model
    kernel = env_step_kernel_parallel if parallel else env_step_kernel
    torque, gear = _actions(n, 1)[0]
    gear[:] = 0
    args = (
        env._state,
        torque,
        gear,
        m.record,
        m.tables,
        env._knots,
        env._obs,
        env._mask,
        env._reward,
        env._terms,
        env._terminated,
        env._truncated,
    )

    def step():
        kernel(*args)

    for _ in range(50):
        step()
    return _rate(step, n, seconds, 5000 if n == 1 else 20)


def bench_single(seconds: float, commanded: bool) -> float:
    plant = SingleVehiclePlant("ftp_hudds")
    plant.reset()
    cmd = (
        ActuatorCommand(
            engine_torque_request_nm=300.0, brake_demand_mps2=0.0, gear_request=GearRequest.HOLD
        )
        if commanded
        else ActuatorCommand()
    )

    def step():
        if plant.done:
            plant.reset()
        plant.step(cmd)

    for _ in range(20):
        step()
    return _rate(step, 1, seconds, 200)


def bench_anchor(n: int, seconds: float) -> float:
    """Plain numpy: point mass, eq. (8) without powertrain, 10 Euler steps per control step."""
    v = np.full(n, 10.0)
    x = np.zeros(n)
    force = np.full(n, 3000.0)
    m, dt, cr, cda = 9070.0, 0.01, 0.015 * 9070.0 * 9.81, 0.5 * 1.2 * 0.8 * 7.71

    def step():
        nonlocal v, x
        for _ in range(SUBSTEPS):
            a = (force - cr - cda * v * v) / m
            v_new = np.maximum(v + a * dt, 0.0)
            x = x + 0.5 * (v + v_new) * dt
            v = v_new

    return _rate(step, n, seconds, 200 if n == 1 else 20)


def bench_cycles() -> list[dict]:
    rows = []
    baseline = BaselineController()
    run_policy(baseline, "nycc", record_trace=False)  # warm-up
    for name in shipped_cycle_names():
        res = run_policy(baseline, name, record_trace=False)
        rows.append(
            {
                "cycle": name,
                "duration_s": res.metrics.duration_s,
                "wall_s": res.wall_time_s,
                "real_time_factor": res.metrics.duration_s / res.wall_time_s,
                "mpg": res.metrics.mpg,
                "collisions": res.metrics.collisions,
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="timing window per figure")
    parser.add_argument("--no-cycles", action="store_true", help="skip the per-cycle baseline")
    parser.add_argument("--json", type=Path, help="write the figures here")
    args = parser.parse_args(argv)
    s = args.seconds
    threads = numba.config.NUMBA_NUM_THREADS

    print("compiling kernels (cached after the first run) ...", flush=True)
    VecPlantEnv(2, "nycc", parallel=True).reset(seed=0)
    figures = {
        "anchor_numpy_n1": bench_anchor(1, s),
        "anchor_numpy_n1024": bench_anchor(1024, s),
        "env_step_n1": bench_env(1, s),
        "env_step_n1024": bench_env(1024, s),
        "env_step_n1024_parallel": bench_env(1024, s, parallel=True),
        "kernel_n1": bench_kernel(1, s),
        "kernel_n1024": bench_kernel(1024, s),
        "single_vehicle_commanded": bench_single(s, commanded=True),
        "single_vehicle_baseline": bench_single(s, commanded=False),
    }
    width = max(len(k) for k in figures)
    print(
        f"\n{'figure':<{width}}  {'control steps/s':>16}  {'physics steps/s':>16}  {'vs numpy':>9}"
    )
    for key, rate in figures.items():
        anchor = figures["anchor_numpy_n1024" if "1024" in key else "anchor_numpy_n1"]
        print(f"{key:<{width}}  {rate:16,.0f}  {rate * SUBSTEPS:16,.0f}  {rate / anchor:8.2f}x")
    print(
        f"\ntarget N=1     >= {TARGET_SINGLE:,.0f}/s : env.step {figures['env_step_n1']:,.0f}/s "
        f"= {figures['env_step_n1'] / TARGET_SINGLE:.2f}x target"
    )
    print(
        f"target N=1024  >= {TARGET_BATCH:,.0f}/s : env.step {figures['env_step_n1024']:,.0f}/s "
        f"= {figures['env_step_n1024'] / TARGET_BATCH:.2f}x target (1 thread); "
        f"{figures['env_step_n1024_parallel']:,.0f}/s "
        f"= {figures['env_step_n1024_parallel'] / TARGET_BATCH:.2f}x ({threads} threads)"
    )
    cycles = [] if args.no_cycles else bench_cycles()
    if cycles:
        print(f"\n{'baseline on':<14} {'sim s':>7} {'wall s':>7} {'x real time':>11} {'MPG':>6}")
        for row in cycles:
            print(
                f"{row['cycle']:<14} {row['duration_s']:7.0f} {row['wall_s']:7.2f} "
                f"{row['real_time_factor']:11.0f} {row['mpg']:6.2f}"
            )
    if args.json:
        doc = {
            "figures_control_steps_per_s": figures,
            "substeps_per_control_step": SUBSTEPS,
            "cycles": cycles,
            "machine": {
                "python": platform.python_version(),
                "numpy": np.__version__,
                "numba": numba.__version__,
                "cpu": platform.processor() or platform.machine(),
                "numba_threads": threads,
            },
        }
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
