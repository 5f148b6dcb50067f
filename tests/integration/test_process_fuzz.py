"""Fuzzed frames onto the bus of a running controller process, and the same frames through the
log decoder (the short version of ``bench/process_fuzz.py``, docs/reliability.md)."""

from __future__ import annotations

import pytest

from plant_sim.process_fuzz import run_process_fuzz


@pytest.mark.slow
def test_fuzzed_frames_through_the_controller_process_and_the_decoder(tmp_path):
    r = run_process_fuzz(20_000, tmp_path, junk_per_period=100, stale_every=60)
    assert r.fuzzed_frames == 20_000
    assert r.controller_exit == 0, r.controller_stderr_tail
    assert "Traceback" not in r.controller_stderr_tail
    assert r.envelope_checked >= r.cycles >= r.periods > 150  # every cycle was checked ...
    assert r.cycles == r.periods + r.extra_triggers  # one per trigger, mutated CCVS1 included
    assert r.envelope_violations == 0  # ... and none left the envelope
    assert r.active_cycles > 0  # the envelope was exercised in ACTIVE, not only PASSIVE
    assert r.stale_entered_active >= 1 and r.stale_handed_back == r.stale_entered_active
    assert all(p <= 1 for p in r.handback_periods)  # within a period of the inputs going stale
    assert sum(v for k, v in r.kinds.items() if k.startswith("mutated")) > 50
    d = r.decoder
    assert "error" not in d, d
    assert d["frames"] + d["bad_records"] == r.log_records  # nothing lost ...
    assert d["bad_records"] == r.log_garbled > 10  # ... every bad record counted
    assert d["wrong_length_frames"] > 0 and d["unknown_frames"] > 10_000
