"""Mean eq. (7) reward per step of the baseline family and the DP oracle on ftp_hudds.

    python bench/reward_landscape.py

Shows how flat reward A is along the shift axis (docs/training.md, session 4): a baseline that
shifts 209 times fewer at -6.3 % MPG scores better than the plain baseline.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.baseline import BaselineConfig, BaselineController
from plant_sim.cycles import load_cycle
from plant_sim.dp import DpGearPolicy
from plant_sim.env import VecPlantEnv
from plant_sim.metrics import metrics_from_state
from plant_sim.params import PlantParams
from plant_sim.rollout import make_policy, plan_dp


def run(policy, cycle, params, k: int = 1):
    """Metrics and the mean reward per step under weight sets A and B."""
    rewards = {}
    for rw in ("A", "B"):
        env = VecPlantEnv(
            1,
            cycle,
            params,
            reward=rw,
            terminate_on_collision=False,
            autoreset=False,
            gear_decision_steps=k,
        )
        policy.reset(1)
        obs, info = env.reset(seed=0)
        total, n = 0.0, 0
        for _ in range(env.model.num_steps):
            torque, gear = policy.act(obs, info["gear_mask"], env.signals())
            obs, r, _term, trunc, info = env.step((torque, gear))
            total += float(r[0])
            n += 1
            if trunc[0]:
                break
        rewards[rw] = total / n
    return metrics_from_state(env.state[0]), rewards


def main() -> int:
    params = PlantParams()
    cycle = load_cycle("ftp_hudds")
    rows = [
        ("baseline, every step", make_policy("baseline", params), 1),
        ("baseline, 1 s period", make_policy("baseline", params), 10),
        (
            "baseline q_c 0.32, 1 s",
            BaselineController(spec=params.vehicle, config=BaselineConfig(shift_cost_gps=0.32)),
            10,
        ),
    ]
    base_mpg = None
    for name, policy, k in rows:
        m, r = run(policy, cycle, params, k)
        base_mpg = base_mpg or m.mpg
        print(
            f"{name:24s} MPG {m.mpg:.3f} ({100 * (m.mpg / base_mpg - 1):+.2f} %) RMSE "
            f"{m.accel_rmse:.3f} shifts {m.shifts:4d}  reward A {r['A']:.5f}  B {r['B']:.5f}",
            flush=True,
        )
    schedule, _ = plan_dp(cycle, params)
    m, r = run(DpGearPolicy(schedule, params.vehicle), cycle, params)
    print(
        f"{'DP-oracle shifting':24s} MPG {m.mpg:.3f} ({100 * (m.mpg / base_mpg - 1):+.2f} %) "
        f"RMSE {m.accel_rmse:.3f} shifts {m.shifts:4d}  reward A {r['A']:.5f}  B {r['B']:.5f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
