"""The controller's one-vehicle float twins give bit-identical results to the batch numpy
functions they stand in for (pedals, shift feasibility, motoring torque, actuation split)."""

from __future__ import annotations

import math

import numpy as np

from controller.actuation import wheel_torque_to_actuators, wheel_torque_to_actuators_one
from controller.engine_map import interp_one, load_engine_map
from controller.floats import np_maximum, np_minimum
from controller.pedals import PedalMap, pedals_to_accel_one
from controller.vehicle_spec import VehicleSpec


def _same(a: float, b) -> bool:
    b = float(b)
    return (a != a and b != b) or (a == b and math.copysign(1.0, a) == math.copysign(1.0, b))


def test_float_max_min_follow_numpy_on_ties_and_nan():
    vals = [0.0, -0.0, 1.0, -1.0, math.inf, -math.inf, math.nan]
    for a in vals:
        for b in vals:
            assert _same(np_maximum(a, b), np.maximum(a, b)), (a, b)
            assert _same(np_minimum(a, b), np.minimum(a, b)), (a, b)


def test_pedals_twin_is_bit_identical():
    pm = PedalMap()
    rng = np.random.default_rng(0)
    acc = np.concatenate([rng.uniform(-10, 110, 3000), np.arange(0, 100.4, 0.4), [0.0, -0.0]])
    brk = np.concatenate([rng.uniform(-10, 110, 3000), np.zeros(252)])
    rng.shuffle(brk)
    pairs = [*zip(acc.tolist(), brk.tolist()), (-0.0, -0.0), (0.0, -0.0), (math.nan, 0.0)]
    pairs += [(0.0, math.nan), (math.inf, 0.0), (-math.inf, 5.0)]
    for a, b in pairs:
        want = pm.to_accel(a, b)
        got = pedals_to_accel_one(a, b, pm.accel_full_scale_mps2, pm.brake_full_scale_mps2)
        assert _same(got, want), (a, b, got, want)


def test_shift_feasibility_twin_is_bit_identical():
    dt = VehicleSpec().drivetrain
    rng = np.random.default_rng(1)
    for speed in np.concatenate([rng.uniform(0, 40, 400), [0.0]]).tolist():
        for gear in range(1, dt.num_gears + 1):
            for sip in (False, True):
                want = dt.feasible_shift_mask(np.array([speed]), np.array([gear]), np.array([sip]))
                down, up = dt.feasible_shift_one(speed, gear, sip)
                assert [down, True, up] == want[0].tolist(), (speed, gear, sip)


def test_interp_twin_is_bit_identical_on_and_between_breakpoints():
    em = load_engine_map()
    xp, fp = em.curve_speed_rpm, em.motoring_torque_curve_nm
    rng = np.random.default_rng(2)
    xs = np.concatenate(
        [xp, np.nextafter(xp, np.inf), rng.uniform(xp[0] - 500, xp[-1] + 500, 5000)]
    )
    xpt, fpt = tuple(xp.tolist()), tuple(fp.tolist())
    for x in xs.tolist():
        assert _same(interp_one(x, xpt, fpt), np.interp(x, xp, fp)), x
        assert _same(em.motoring_torque_one(x), em.motoring_torque_nm(x)), x
    assert math.isnan(interp_one(math.nan, xpt, fpt))


def test_actuation_twin_is_bit_identical():
    spec, em = VehicleSpec(), load_engine_map()
    rng = np.random.default_rng(3)
    n = 4000
    torque = np.concatenate([rng.uniform(-60000, 30000, n), [0.0, -0.0, math.nan, math.inf]])
    speed = np.concatenate([rng.uniform(0, 35, n), [0.0, 5.0, 10.0, 20.0]])
    gear = np.concatenate([rng.integers(1, spec.drivetrain.num_gears + 1, n), [1, 2, 3, 12]])
    engaged = np.concatenate([rng.random(n) < 0.8, [True, False, True, True]])
    for t, v, g, e in zip(torque.tolist(), speed.tolist(), gear.tolist(), engaged.tolist()):
        want = wheel_torque_to_actuators(
            np.array([t]), np.array([v]), np.array([g]), np.array([e]), spec, em
        )
        eng, xbr = wheel_torque_to_actuators_one(t, v, g, e, spec, em)
        assert _same(eng, want.engine_torque_nm[0]), (t, v, g, e)
        assert _same(xbr, want.xbr_accel_mps2[0]), (t, v, g, e)
