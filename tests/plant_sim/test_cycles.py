"""Shipped drive cycles and user CSV loading with errors that name the file and line."""

from __future__ import annotations

import pytest

from plant_sim.cycles import CycleError, load_cycle, shipped_cycle_names

# duration s, distance km (SOURCES.md table)
PUBLISHED = {
    "ftp75": (1874, 17.769),
    "hudds": (1060, 8.935),
    "artemis_urban": (993, 4.870),
    "artemis_road": (1081, 17.272),
    "wltc3": (1800, 23.266),
    "udds": (1369, 11.990),
    "hwfet": (765, 16.507),
    "us06": (600, 12.888),
    "nycc": (598, 1.898),
}


def test_every_shipped_cycle_loads_and_matches_its_published_figures():
    assert set(shipped_cycle_names()) == set(PUBLISHED) | {"ftp_hudds"}
    for name, (duration, km) in PUBLISHED.items():
        cyc = load_cycle(name)
        assert cyc.duration_s == duration
        assert cyc.distance_m / 1000 == pytest.approx(km, abs=0.002)
        assert cyc.speed_mps[0] == 0.0 and cyc.speed_mps[-1] == 0.0


def test_ftp_hudds_is_ftp75_then_hudds():
    combo, ftp, hudds = load_cycle("ftp_hudds"), load_cycle("ftp75"), load_cycle("hudds")
    assert combo.duration_s == ftp.duration_s + 1 + hudds.duration_s == 2935
    assert combo.distance_m == pytest.approx(ftp.distance_m + hudds.distance_m)
    assert combo.time_s.size == ftp.time_s.size + hudds.time_s.size
    assert combo.time_s[ftp.time_s.size] == 1875.0


def test_a_plus_b_mix_runs_cycles_back_to_back(tmp_path):
    path = tmp_path / "mine.csv"
    path.write_text("time_s,speed_mps\n0,0\n10,5.5\n20,0\n")
    mix = load_cycle(f"nycc+{path}")
    nycc = load_cycle("nycc")
    assert mix.name == f"nycc+{path}"
    assert mix.duration_s == nycc.duration_s + 1 + 20.0
    assert mix.distance_m == pytest.approx(nycc.distance_m + 55.0)
    with pytest.raises(CycleError, match="empty part"):
        load_cycle("nycc+")
    with pytest.raises(CycleError, match="unknown cycle 'nope'"):
        load_cycle("nycc+nope")


def test_user_csv(tmp_path):
    path = tmp_path / "mine.csv"
    path.write_text("time_s,speed_mps\n0,0\n10,5.5\n20,0\n")
    cyc = load_cycle(path)
    assert cyc.name == "mine" and cyc.duration_s == 20.0
    assert cyc.distance_m == pytest.approx(55.0)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("", "line 1: empty file"),
        ("t,v\n0,0\n", "line 1: expected header time_s,speed_mps"),
        ("time_s,speed_mps\n0,0\n1,abc\n", "line 3: not a number"),
        ("time_s,speed_mps\n0,0\n1\n", "line 3: expected 2 fields"),
        ("time_s,speed_mps\n0,0\n1,2\n1,3\n", "line 4: time 1.0 s does not increase"),
        ("time_s,speed_mps\n0,0\n1,-2\n", "line 3: negative speed"),
        ("time_s,speed_mps\n5,0\n6,1\n", "line 2: the first time must be 0 s"),
        ("time_s,speed_mps\n0,0\n1,nan\n", "line 3: non-finite"),
        ("time_s,speed_mps\n0,0\n1,100\n", "line 3: speed 100.0 m/s is above 300 km/h"),
        ("time_s,speed_mps\n0,0\n\n2,1\n", "line 3: empty line"),
        ("time_s,speed_mps\n0,0\n", "needs at least 2 samples"),
    ],
)
def test_malformed_csv_names_file_and_line(tmp_path, content, message):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(CycleError) as info:
        load_cycle(str(path))
    assert str(path) in str(info.value)
    assert message in str(info.value)


def test_unknown_names_and_missing_files():
    with pytest.raises(CycleError, match=r"unknown cycle 'nope'.*ftp_hudds"):
        load_cycle("nope")
    with pytest.raises(CycleError, match="no such cycle file"):
        load_cycle("/nonexistent/cycle.csv")


def test_excel_bom_and_trailing_blank_lines_are_accepted(tmp_path):
    """Excel's "CSV UTF-8" starts with a byte-order mark; editors leave blank lines at the end."""
    path = tmp_path / "excel.csv"
    path.write_bytes("\ufefftime_s,speed_mps\r\n0,0\r\n10,5.5\r\n20,0\r\n\r\n\r\n".encode())
    cyc = load_cycle(path)
    assert cyc.time_s.tolist() == [0.0, 10.0, 20.0]
    assert cyc.speed_mps.tolist() == [0.0, 5.5, 0.0]


@pytest.mark.parametrize(
    ("column", "value", "mps"),
    [("speed_kph", 36.0, 10.0), ("speed_kph", 50.0, 50.0 / 3.6), ("speed_mph", 10.0, 4.4704)],
)
def test_kph_and_mph_headers_convert_exactly(tmp_path, column, value, mps):
    path = tmp_path / "units.csv"
    path.write_text(f"time_s,{column}\n0,0\n1,{value}\n2,0\n")
    cyc = load_cycle(path)
    assert cyc.speed_mps[1] == mps  # exact: the same float as the hand conversion


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("\ufefft,v\n0,0\n", "line 1: expected header time_s,speed_mps or time_s,speed_kph"),
        ("time_s,speed_kmh\n0,0\n1,2\n", "got ['time_s', 'speed_kmh']"),
        ("time_s,speed_kph\n0,0\n1,400\n", "above 300 km/h (wrong unit? the header says"),
        ("\n\n", "line 1: empty file"),
    ],
)
def test_lenient_reader_keeps_clear_errors(tmp_path, content, message):
    path = tmp_path / "bad.csv"
    path.write_text(content, encoding="utf-8")
    with pytest.raises(CycleError) as info:
        load_cycle(str(path))
    assert str(path) in str(info.value) and message in str(info.value)
