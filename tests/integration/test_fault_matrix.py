"""The short fault matrix: plant and controller processes through ``ecoshift faultbus``.

A few rows of ``bench/fault_matrix.py`` (docs/reliability.md) on a 60 s cycle in lockstep, with
authenticated commands as in the demo: every row must complete with no collision, no command
outside the supervisor's envelope and no corrupted command applied, and the relay must account
for every frame.
"""

from __future__ import annotations

import math

import pytest
from closed_loop_helpers import write_short_cycle

from controller.secoc import write_key_file
from plant_sim.fault_matrix import MatrixConfig, Row, format_table, run_row

CMDS = "TSC1+XBR+TC1+EcoAuth"
ROWS = [
    Row("fault-free"),
    Row("drop 0.01", ("drop:p=0.01",)),
    Row("bitflip 0.05 (commands)", (f"bitflip:p=0.05,ids={CMDS}",)),
    # a burst every second of wall time from the plant's first frame: on a quiet host the 60 s
    # drive takes ~3 s of wall time after a controller start-up of ~2 s (one burst every 4 s
    # missed it), on a loaded one it takes longer and meets more bursts; either way some find
    # the controller ACTIVE (the driver re-presses the eco switch after each hand-back)
    Row("outage 300 ms", ("outage:duration_ms=300,every_ms=1000,start_ms=1000",)),
    Row("controller killed + restarted", event="kill_controller", event_after_periods=100),
]


@pytest.mark.slow
def test_short_fault_matrix(tmp_path):
    cfg = MatrixConfig(
        cycle=str(write_short_cycle(tmp_path / "short.csv")),
        key_file=write_key_file(tmp_path / "bus.key"),
        plant_timeout_s=240,
        # an answer later than the plant's wait is a lost command (a hand-back, 0 % ACTIVE
        # after it without a re-press): 0.3 s, not the bench's 0.1 s, so a loaded CI host's
        # slow answers are not a fault; only lost frames cost the wait
        command_timeout_s=0.3,
    )
    results = {r.name: run_row(r, cfg, tmp_path / f"row{i}") for i, r in enumerate(ROWS)}
    table = format_table(list(results.values()), results["fault-free"])
    for r in results.values():
        assert r.completed, (r.name, r.notes, table)
        assert r.collisions == 0, (r.name, table)
        assert r.out_of_envelope == 0, (r.name, table)
        assert r.corrupted_accepted == 0, (r.name, table)
        assert not [n for n in r.notes if "balance" in n], r.notes  # relay lost nothing
        assert not [n for n in r.notes if "no summary" in n], r.notes  # envelope counted
        assert not [n for n in r.notes if "no frame" in n], r.notes  # the controller heard it
    ref = results["fault-free"]
    assert ref.active_frac > 0.9 and not any(ref.faults.values())
    flips = results["bitflip 0.05 (commands)"]
    assert flips.faults["b2a"]["bitflip"] > 50  # the relay really corrupted commands ...
    assert not flips.faults["a2b"]  # ... and only the controller's
    assert results["drop 0.01"].faults["a2b"]["drop"] > 20
    out = results["outage 300 ms"]
    assert out.onsets >= 1 and len(out.handback_ms) >= 1, table  # ACTIVE at some burst ...
    assert all(math.isfinite(ms) for ms in out.handback_ms), table  # ... handed back at each
    assert out.handback_ms[0] < 1000, table  # the first within a second of wall time
    assert out.eco_presses > 0  # the driver re-pressed: ACTIVE again after a hand-back
    killed = results["controller killed + restarted"]
    assert killed.fallback_periods > 0  # the plant's own baseline took over
    for r in results.values():  # every row drove the same cycle to a comparable result
        assert r.mpg == pytest.approx(ref.mpg, rel=0.05), table
