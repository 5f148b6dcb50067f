"""The baseline on real cycles: a plausible heavy-truck MPG, city lower than FTP/HUDDS, no crash."""

from __future__ import annotations

import functools
from dataclasses import replace

import pytest

from controller.baseline import BaselineController
from plant_sim.cycles import shipped_cycle_names
from plant_sim.params import PlantParams
from plant_sim.road import GradeProfile
from plant_sim.rollout import run_policy


@functools.cache
def _run(cycle: str):
    return run_policy(BaselineController(), cycle, record_trace=False).metrics


def test_ftp_hudds_gives_a_heavy_truck_figure():
    m = _run("ftp_hudds")
    assert 5.0 <= m.mpg <= 10.0  # the paper's baseline: 7.02 MPG
    assert m.collisions == 0 and m.min_gap_m > 0.0
    assert m.distance_km == pytest.approx(26.70, abs=0.05)  # follows the lead all the way
    assert 0.05 < m.accel_rmse < 0.5  # paper: 0.34 m/s²
    assert 200 < m.shifts < 900  # paper: 466
    assert m.shift_overrides == 0  # the baseline only asks for feasible shifts


def test_artemis_urban_burns_more_per_mile_than_ftp_hudds():
    urban = _run("artemis_urban")
    assert urban.mpg < _run("ftp_hudds").mpg  # paper: 5.65 < 7.02
    assert urban.collisions == 0


@pytest.mark.slow
@pytest.mark.parametrize("cycle", [c for c in shipped_cycle_names() if c != "ftp_hudds"])
def test_no_collision_on_any_shipped_cycle(cycle):
    m = _run(cycle)
    assert m.collisions == 0 and m.min_gap_m > 0.0
    assert 4.0 < m.mpg < 12.0


def test_a_heavier_truck_and_an_uphill_road_burn_more():
    base = _run("nycc")
    heavy_spec = replace(PlantParams().vehicle, mass_kg=1.5 * 9070.0)
    heavy = run_policy(
        BaselineController(spec=heavy_spec), "nycc", PlantParams(vehicle=heavy_spec),
        record_trace=False,
    ).metrics  # fmt: skip
    hill = run_policy(
        BaselineController(), "nycc", grade=GradeProfile.from_percent([0.0], [1.0]),
        record_trace=False,
    ).metrics  # fmt: skip
    assert heavy.mpg < 0.9 * base.mpg and heavy.collisions == 0
    assert hill.mpg < 0.9 * base.mpg and hill.collisions == 0
