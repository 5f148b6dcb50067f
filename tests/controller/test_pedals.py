"""A_des <-> pedal positions: quantisation to J1939's 0.4 %/bit and the inverse."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.pedals import PedalMap, PedalMapError


def test_pedals_to_accel_to_pedals_is_exact_on_every_bus_value():
    pm = PedalMap()
    raw = np.arange(0, 251)  # SPN 91 / 521 valid raw values 0..250 (0..100 %)
    pct = raw * 0.4  # what a DBC decoder returns
    for acc, brk in ((pct, np.zeros_like(pct)), (np.zeros_like(pct), pct)):
        a = pm.to_accel(acc, brk)
        acc2, brk2 = pm.to_pedals(a)
        np.testing.assert_array_equal(acc2, acc)
        np.testing.assert_array_equal(brk2, brk)


@given(st.floats(min_value=-8.0, max_value=2.0, allow_nan=False))
def test_accel_round_trip_within_half_a_step(a):
    pm = PedalMap()
    back = float(pm.quantize(a))
    step = 0.004 * (2.0 if a >= 0 else 8.0)
    assert abs(back - a) <= step / 2 + 1e-12
    acc, brk = pm.to_pedals(a)
    assert acc == 0.0 or brk == 0.0  # never both pedals


def test_limits_and_conventions():
    pm = PedalMap()
    acc, brk = pm.to_pedals(np.array([5.0, 2.0, 1.0, 0.0, -4.0, -20.0]))
    np.testing.assert_allclose(acc, [100.0, 100.0, 50.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(brk, [0.0, 0.0, 0.0, 0.0, 50.0, 100.0])
    # both pressed on a real bus: the brake wins
    assert pm.to_accel(40.0, 10.0) == pytest.approx(-0.8)
    # out-of-range pedal values are clipped
    assert pm.to_accel(150.0, 0.0) == pytest.approx(2.0)


def test_validation():
    with pytest.raises(PedalMapError, match="brake_full_scale_mps2"):
        PedalMap(brake_full_scale_mps2=0.0)
