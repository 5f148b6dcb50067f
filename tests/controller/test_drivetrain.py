"""Gear ratios, engine speed from road speed, and the shift feasibility rule."""

from __future__ import annotations

import numpy as np
import pytest

from controller.drivetrain import (
    RTLO_12610B_FINAL_DRIVE,
    RTLO_12610B_RATIOS,
    DrivetrainError,
    DrivetrainSpec,
    load_gearbox,
)


def test_defaults_equal_the_shipped_transmission_file():
    spec = load_gearbox()
    assert spec.gear_ratios == RTLO_12610B_RATIOS
    assert spec.final_drive_ratio == RTLO_12610B_FINAL_DRIVE == 4.33
    assert DrivetrainSpec() == spec
    other = load_gearbox("Eaton Fuller RTX-13710C (10-speed overdrive)")
    assert other.gear_ratios[0] == 12.8 and other.final_drive_ratio == 3.25
    with pytest.raises(DrivetrainError, match="unknown gearbox 'x'"):
        load_gearbox("x")


def test_engine_speed_matches_the_source_notes():
    spec = DrivetrainSpec()
    # SOURCES.md: ~1536 rpm at 90 km/h in 10th, 0.62 m/s at 600 rpm in 1st
    assert spec.engine_speed_rpm(90 / 3.6, 10) == pytest.approx(1536, abs=1)
    assert spec.gear_idle_speed_mps()[0] == pytest.approx(0.62, abs=0.005)
    assert spec.output_shaft_speed_rpm(10.0) == pytest.approx(10 / 0.498 * 4.33 * 60 / 2 / np.pi)


def test_feasibility_rule():
    spec = DrivetrainSpec()
    v = np.array([0.0, 0.0, 0.0, 10.0, 10.0, 10.0, 30.0])
    g = np.array([1, 5, 10, 7, 6, 10, 9])
    mask = spec.feasible_shift_mask(v, g)
    down, hold, up = mask[:, 0], mask[:, 1], mask[:, 2]
    assert hold.all()
    # standstill: no upshift (below idle), downshift towards a launch gear allowed, none from 1st
    assert list(down[:3]) == [False, True, True] and not up[:3].any()
    # 10 m/s in 7th: 1511 rpm; 6th 2043 rpm and 8th 1121 rpm are both inside [600, 2500]
    assert down[3] and up[3]
    # 10 m/s in 6th: 5th would be 2757 rpm > 2500 -> no downshift
    assert not down[4] and up[4]
    # 10th: no upshift
    assert not up[5]
    # 30 m/s in 9th: 2491 rpm; 8th would overspeed
    assert not down[6] and up[6]
    # shift in process (or lock-out): only hold
    busy = spec.feasible_shift_mask(v, g, np.ones(v.size, dtype=bool))
    assert not busy[:, [0, 2]].any() and busy[:, 1].all()


def test_upshift_needs_idle_speed_in_the_higher_gear_exactly():
    spec = DrivetrainSpec()
    idle_v = spec.gear_idle_speed_mps()
    g = np.array([3, 3])
    v = np.array([idle_v[3] * (1 - 1e-9), idle_v[3] * (1 + 1e-9)])
    assert list(spec.feasible_shift_mask(v, g)[:, 2]) == [False, True]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"gear_ratios": (2.0,)}, "at least 2 gears"),
        ({"gear_ratios": (2.0, 3.0)}, "strictly decrease"),
        ({"gear_ratios": (2.0, -1.0)}, "positive"),
        ({"final_drive_ratio": 0.0}, "final_drive_ratio"),
        ({"driveline_efficiency": 1.2}, "driveline_efficiency"),
        ({"wheel_radius_m": -0.5}, "wheel_radius_m"),
        ({"idle_speed_rpm": 3000.0}, "idle_speed_rpm < max_speed_rpm"),
    ],
)
def test_validation_names_the_field(kwargs, message):
    with pytest.raises(DrivetrainError, match=message):
        DrivetrainSpec(**kwargs)
