"""The VECTO 220 kW engine map: data, interpolant, bounds and cut-off."""

from __future__ import annotations

import csv
from importlib import resources

import numpy as np
import pytest

from controller.engine_map import (
    DIESEL_DENSITY_KG_PER_L,
    EngineMapError,
    load_engine_map,
    read_engine_info,
    read_numeric_csv,
)


def _points() -> np.ndarray:
    ref = resources.files("controller") / "data" / "engine_fuel_map.csv"
    rows = list(csv.reader(ref.read_text("utf-8").splitlines()))[1:]
    return np.array(rows, dtype=float)


def test_map_reproduces_every_data_point_below_full_load():
    emap = load_engine_map()
    pts = _points()
    assert pts.shape == (146, 3)
    fuel = emap.fuel_rate_gps(pts[:, 0], pts[:, 1])
    below = pts[:, 1] <= emap.full_load_torque_nm(pts[:, 0])
    # grid sampling (10 rpm x 5 N·m) of a piecewise-linear surface: exact up to rounding
    np.testing.assert_allclose(fuel[below], pts[below, 2], atol=2e-9)
    # the few top points lie up to 1.3 N·m above the full-load curve and are clipped to it
    assert np.max(np.abs(fuel[~below] - pts[~below, 2])) < 0.02


def test_full_load_and_motoring_curves():
    emap = load_engine_map()
    assert emap.full_load_torque_nm(600) == pytest.approx(600.0)
    assert emap.full_load_torque_nm(1400) == pytest.approx(1200.0)
    assert emap.full_load_torque_nm(2600) == pytest.approx(0.0)
    assert emap.full_load_torque_nm(2700) == 0.0  # beyond the no-load governed speed
    assert emap.motoring_torque_nm(1000) == pytest.approx(-62.025357)
    assert emap.max_power_w() == pytest.approx(219.8e3, rel=2e-3)
    assert emap.idle_speed_rpm == 600.0
    assert emap.max_speed_rpm == 2500.0
    assert emap.max_curve_speed_rpm == 2600.0


def test_fuel_cut_off_at_and_below_motoring_and_idle_fuel():
    emap = load_engine_map()
    speeds = np.linspace(600, 2600, 41)
    mot = emap.motoring_torque_nm(speeds)
    assert np.all(emap.fuel_rate_gps(speeds, mot) == 0.0)
    assert np.all(emap.fuel_rate_gps(speeds, mot - 50.0) == 0.0)
    assert np.all(emap.fuel_rate_gps(speeds, mot + 5.0) > 0.0)
    assert emap.fuel_rate_gps(600, 0.0) == pytest.approx(0.17722222)


def test_fuel_is_monotone_in_torque_and_bounded_by_full_load():
    emap = load_engine_map()
    for s in np.arange(600.0, 2600.0, 37.0):
        torque = np.linspace(emap.motoring_torque_nm(s), emap.full_load_torque_nm(s), 200)
        fuel = emap.fuel_rate_gps(np.full_like(torque, s), torque)
        assert np.all(np.diff(fuel) >= -1e-12), s
        above = emap.fuel_rate_gps(s, emap.full_load_torque_nm(s) + 300.0)
        assert above == pytest.approx(fuel[-1])  # clipped to the full-load curve


def test_bsfc_minimum_matches_the_source_check():
    emap = load_engine_map()
    s = np.arange(600.0, 2500.0, 10.0)
    bsfc = emap.bsfc_g_per_kwh(s, emap.full_load_torque_nm(s))
    assert np.nanmin(bsfc) == pytest.approx(191.1, abs=0.1)
    assert s[np.nanargmin(bsfc)] == 1600.0
    assert emap.max_fuel_rate_gps == pytest.approx(12.22, abs=0.01)


def test_engine_info_and_inertia():
    info = read_engine_info("engine")
    assert float(info["inertia"]) == load_engine_map().inertia_kgm2 == 3.789
    assert float(info["idle_speed"]) == 600.0
    with pytest.raises(EngineMapError, match="no rows for engine 'nope'"):
        read_engine_info("nope")
    assert 0.82 <= DIESEL_DENSITY_KG_PER_L <= 0.845


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("a,b,c\n1,2,3\n", "line 1: expected header"),
        ("speed_rpm,torque_nm,fuel_g_per_s\n600,0,0.1\n800,x,0.2\n", "line 3: not a number"),
        ("speed_rpm,torque_nm,fuel_g_per_s\n600,0\n", "line 2: expected 3 fields"),
        ("speed_rpm,torque_nm,fuel_g_per_s\n600,nan,1\n", "line 2: non-finite"),
        ("speed_rpm,torque_nm,fuel_g_per_s\n", "no data rows"),
    ],
)
def test_malformed_map_files_name_file_and_line(text, message):
    with pytest.raises(EngineMapError, match=f"bad.csv: {message}"):
        read_numeric_csv("bad.csv", text, ["speed_rpm", "torque_nm", "fuel_g_per_s"])
