"""Offline trainer (issue 6): collect over the bus, logs -> transitions, training from logs.

One short closed-loop drive (plant + exploring ONNX controller over a real hub, lockstep) is
collected by ``training.collect`` while python-can's own ``can.logger`` records the same bus;
every test below works on those two real logs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hub_process import start_hub_process, stop_can_logger, stop_process
from offline_helpers import drivable_policy, write_short_cycle

from controller.actuation import engine_to_wheel_torque
from controller.policy import OnnxPolicy
from training.collect import collect
from training.from_logs import (
    DIRAC_LOG_DENSITY,
    AlignConfig,
    RewardModel,
    period_reward,
    sha256_of,
    transitions_from_logs,
)

PERIOD_S = 0.1
SEED = 3


def _start_can_logger(url: str, path: Path) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", "remote", "-c", url, "-f", str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    for _ in range(50):
        line = proc.stdout.readline()
        if "Can Logger" in line or proc.poll() is not None:
            break
    assert proc.poll() is None, "can.logger did not start"
    return proc


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """Collect one drive; python-can's can.logger records the same bus as a candump .log."""
    tmp = tmp_path_factory.mktemp("offline")
    cycle = write_short_cycle(tmp / "short.csv")
    policy = drivable_policy(tmp / "pol.onnx")
    hub, url = start_hub_process()
    try:
        logger = _start_can_logger(url, tmp / "pycan.log")
        try:
            manifest = collect(
                str(policy), [str(cycle)], [SEED], tmp / "logs", "remote", url, progress=False
            )
        finally:
            stop_can_logger(logger, hub)
    finally:
        stop_process(hub)
    return {
        "tmp": tmp,
        "cycle": cycle,
        "policy": policy,
        "manifest": manifest,
        "ours": tmp / "logs" / manifest["runs"][0]["log"],
        "pycan": tmp / "pycan.log",
        "trace": tmp / "logs" / manifest["runs"][0]["trace"],
    }


def test_collect_writes_logs_and_manifest(drive):
    m = drive["manifest"]
    assert m["policy_sha256"] == sha256_of(drive["policy"])
    assert m["seeds"] == [SEED] and m["explore"] is True
    (run,) = m["runs"]
    log = drive["ours"]
    assert log.suffix == ".blf" and run["log_sha256"] == sha256_of(log)
    import can

    with can.LogReader(str(log)) as r:
        assert run["frames"] == sum(1 for _ in r) > 4000
    assert "--explore" in run["commands"]["controller"]
    assert json.loads((log.parent / "manifest.json").read_text()) == m


def test_transitions_match_the_plant_trace(drive):
    """s, T_t and the eq. (7) reward rebuilt from the log agree with the plant's own trace."""
    data = transitions_from_logs([drive["ours"]])
    rep = data.report
    assert rep.bad_records == 0 and rep.unknown_frames == 0 and not rep.gaps
    assert rep.kept > 330 and rep.mu["logged"] > 20
    # every row without a logged mu here is one where the supervisor changed the sample
    assert rep.supervisor_changed == rep.mu.get("dirac", 0) > 0
    assert rep.supervisor_changed_torque + rep.supervisor_changed_gear >= rep.supervisor_changed
    tr = dict(np.load(drive["trace"]))
    from canlog import decode_file

    tables, _ = decode_file(drive["ours"], "dbc/ecoshift.dbc")
    t_first = tables["CCVS1"].timestamp_s[0]  # the plant stamps start_wall + sim time
    model = RewardModel()
    dt = model.spec.drivetrain
    checked = 0
    for seg in data.segments:
        t = seg.transitions
        j = np.round((seg.time_s - t_first) / PERIOD_S).astype(int)
        ok = j >= 1  # trace row j is the state after period j; row j-1 the state at its start
        j, obs = j[ok], t.obs[ok]
        np.testing.assert_allclose(obs[:, 0], tr["speed_mps"][j - 1], atol=1.2e-3)
        np.testing.assert_allclose(obs[:, 1], tr["accel_mps2"][j - 1], atol=5.1e-3)
        np.testing.assert_allclose(obs[:, 2], tr["accel_des_mps2"][j - 1], atol=1e-5)
        np.testing.assert_array_equal(obs[:, 3], tr["selected_gear"][j - 1])
        wheel_ref = (
            engine_to_wheel_torque(
                tr["engine_request_nm"][j],
                dt.total_ratio(tr["gear"][j - 1].astype(int)),
                dt.driveline_efficiency,
            )
            + tr["brake_torque_nm"][j] * tr["brake_overridden"][j]
        )
        assert np.percentile(np.abs(seg.wheel_torque_nm[ok] - wheel_ref), 99) < 200.0
        r_ref, _ = period_reward(
            model,
            tr["accel_des_mps2"][j - 1],
            tr["accel_mps2"][j],
            wheel_ref,
            tr["fuel_rate_gps"][j],
            tr["selected_gear"][j - 1],
            tr["selected_gear"][j],
            tr["speed_mps"][j],
            tr["engine_speed_rpm"][j],
            tr["engine_torque_nm"][j],
            tr["gear"][j] != tr["selected_gear"][j],
        )
        err = np.abs(t.reward[ok] - r_ref)
        assert err.max() < 3e-3, f"worst reward error {err.max()} at trace row {j[err.argmax()]}"
        assert err.mean() < 1e-3
        checked += int(ok.sum())
    assert checked > 330


def test_gear_decision_period_masks_all_but_every_kth_period(drive):
    """With --gear-decision-steps k the stored masks allow shifts only every k-th period (at one
    phase), except a logged shift off that grid at its own row; the data stay those of k = 1."""
    one = transitions_from_logs([drive["ours"]])
    five = transitions_from_logs([drive["ours"]], align=AlignConfig(gear_decision_steps=5))
    assert five.num_transitions == one.num_transitions
    t_first = min(float(s.time_s[0]) for s in one.segments)
    idx, m1, m5, cmd = [], [], [], []
    for a, b in zip(one.segments, five.segments, strict=True):
        np.testing.assert_array_equal(a.transitions.obs, b.transitions.obs)
        np.testing.assert_array_equal(a.transitions.gear_cmd, b.transitions.gear_cmd)
        np.testing.assert_array_equal(a.transitions.reward, b.transitions.reward)
        idx.append(np.round((b.time_s - t_first) / PERIOD_S).astype(int))
        m1.append(a.transitions.gear_mask)
        m5.append(b.transitions.gear_mask)
        cmd.append(b.transitions.gear_cmd)
    idx, m1, m5, cmd = (np.concatenate(x) for x in (idx, m1, m5, cmd))
    rows = np.arange(len(cmd))
    assert np.all(m5 <= m1) and np.all(m5[rows, cmd] == 1)  # the logged action stays possible
    logged_only = m5.copy()
    logged_only[rows, cmd] = 0
    logged_only[:, 1] = 0
    phases = [
        p
        for p in range(5)
        if not logged_only[idx % 5 != p].any()
        and np.array_equal(m5[idx % 5 == p], m1[idx % 5 == p])
    ]
    assert len(phases) == 1, phases
    assert m1[:, [0, 2]].sum() > m5[:, [0, 2]].sum() > 0


def _flat(data, name):
    return np.concatenate([getattr(s.transitions, name) for s in data.segments])


def test_can_logger_recording_gives_the_same_transitions(drive):
    ours = transitions_from_logs([drive["ours"]])
    theirs = transitions_from_logs([drive["pycan"]])
    assert theirs.report.bad_records == 0
    assert theirs.num_transitions == ours.num_transitions
    for name in (
        "obs",
        "next_obs",
        "gear_mask",
        "torque_norm",
        "gear_cmd",
        "reward",
        "log_mu_c",
        "log_mu_d",
    ):
        np.testing.assert_array_equal(_flat(theirs, name), _flat(ours, name), err_msg=name)


def _corrupt(src: Path, dst: Path) -> dict:
    """Periods missing, corrupt lines, unknown IDs and no behaviour frames in a candump log.

    Positions count trigger frames (CCVS1), not seconds: can.logger stamps a lockstep run with
    wall-clock receive times, so a 40 s drive spans a few seconds of log time.
    """
    out, bad, unknown = [], 0, 0
    trigger = accs_after = 0
    for ln in src.read_text().splitlines():
        ident = ln.split()[2].split("#")[0]
        if ident == "18FEF100":
            trigger += 1
        if ident in ("18FF1127", "18FF1227"):  # behaviour frames: a deterministic logger
            continue
        if 200 <= trigger < 220:  # 20 control periods lost (a bus dropout)
            continue
        if ident == "18FEF100" and trigger == 100:  # a trigger frame destroyed
            out.append(ln[: ln.index("#") + 3] + "ZZ\u00ff")
            bad += 1
            continue
        if ident == "08F02D0B" and trigger >= 300:
            accs_after += 1
            if accs_after == 1:  # an ACCS frame garbled into nonsense
                out.append("this is not a candump line")
                bad += 1
                continue
        out.append(ln)
        if 50 <= trigger < 55 and ident == "0CF00400":
            ts = ln.split()[0]
            out.append(f"{ts} vcan0 18FEAA99#0011223344556677 R")  # unknown PGN / SA
            unknown += 1
    dst.write_text("\n".join(out) + "\n")
    return {"bad": bad, "unknown": unknown}


def test_gaps_corrupt_lines_unknown_ids_and_missing_behaviour_frames(drive, tmp_path):
    clean = transitions_from_logs([drive["pycan"]])
    damaged_log = tmp_path / "damaged.log"
    counts = _corrupt(drive["pycan"], damaged_log)
    data = transitions_from_logs([damaged_log])
    rep = data.report
    assert rep.bad_records == counts["bad"] == 2
    assert rep.unknown_frames == counts["unknown"] > 0 and "0x18FEAA99" in rep.unknown_ids
    kinds = [g["kind"] for g in rep.gaps]
    assert kinds.count("heartbeat") == 1
    # wall-clock stamps: time gaps only where the recording itself had them (start-up waits)
    assert kinds.count("time") == len(clean.report.gaps)
    reasons = " | ".join(rep.dropped)
    assert "heartbeat" in reasons and "missing trigger" in reasons and "ACCS" in reasons
    assert rep.segments >= 4
    assert rep.mu == {"dirac": rep.kept} and any("behaviour frames" in n for n in rep.notes)
    assert (
        sum(rep.dropped.values()) + rep.kept
        == clean.report.kept + sum(clean.report.dropped.values()) - 21
    )  # the hole removes 20 triggers, the garbled line one more
    # Every transition kept from the damaged log is the clean log's transition at that time.
    ct = np.concatenate([s.time_s for s in clean.segments])
    dt = np.concatenate([s.time_s for s in data.segments])
    idx = np.searchsorted(ct, dt)
    assert np.array_equal(ct[idx], dt)
    for name in ("obs", "next_obs", "gear_cmd"):
        np.testing.assert_array_equal(_flat(data, name), _flat(clean, name)[idx], err_msg=name)
    np.testing.assert_allclose(
        _flat(data, "torque_norm"), _flat(clean, "torque_norm")[idx], atol=2.5e-3
    )
    np.testing.assert_allclose(_flat(data, "reward"), _flat(clean, "reward")[idx], atol=5e-4)
    assert np.all(_flat(data, "log_mu_c") == DIRAC_LOG_DENSITY)
    assert np.all(_flat(data, "log_mu_d") == 0.0)


def test_offline_training_exports_a_policy_without_the_simulator(
    drive, tmp_path, monkeypatch, capsys
):
    import plant_sim.env
    import plant_sim.rollout
    import plant_sim.vehicle
    from training import offline

    def forbidden(*_a, **_k):
        raise AssertionError("simulator called during offline training")

    monkeypatch.setattr(plant_sim.env.VecPlantEnv, "step", forbidden)
    monkeypatch.setattr(plant_sim.env.VecPlantEnv, "reset", forbidden)
    monkeypatch.setattr(plant_sim.vehicle.SingleVehiclePlant, "step", forbidden)
    monkeypatch.setattr(plant_sim.rollout, "run_policy", forbidden)
    out, exp = tmp_path / "run", tmp_path / "offline.onnx"
    rc = offline.main(
        [
            "--from-logs",
            str(drive["ours"]),
            "--out",
            str(out),
            "--export",
            str(exp),
            "--updates",
            "12",
            "--critic-warmup-updates",
            "4",
            "--bc-steps",
            "50",
            "--no-progress",
        ]
    )
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "transitions:" in text and "behaviour mu:" in text and "Dirac" in text
    pol = OnnxPolicy(exp)
    off = pol.metadata["offline"]
    assert off["logs"][0]["sha256"] == sha256_of(drive["ours"])
    assert off["manifests"][0]["seeds"] == [SEED]
    assert off["manifests"][0]["sha256"] == sha256_of(drive["ours"].parent / "manifest.json")
    assert "--from-logs" in off["command"] and off["seed"] == 0
    run = json.loads((out / "run.json").read_text())
    assert run["learner_updates"] == 16
    a = pol.act_full(np.array([[10.0, 0.0, 0.5, 4.0]]), np.array([[1.0, 1.0, 1.0]]))
    assert np.isfinite(a.torque_mean).all()


def test_missing_mu_behaviour_cloning(drive, tmp_path, capsys):
    from training import offline

    damaged_log = tmp_path / "nobhv.log"
    _corrupt(drive["pycan"], damaged_log)
    rc = offline.main(
        [
            "--from-logs",
            str(damaged_log),
            "--out",
            str(tmp_path / "r"),
            "--updates",
            "3",
            "--critic-warmup-updates",
            "1",
            "--bc-steps",
            "20",
            "--missing-mu",
            "bc",
            "--no-progress",
        ]
    )
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "estimated by behaviour cloning" in text
    q = json.loads((tmp_path / "r" / "quality.json").read_text())
    assert q["bad_records"] == 2 and q["behaviour_mu"] == {"bc": q["transitions_kept"]}
    # the same --out again: refused before any work, the run's files untouched
    argv = ["--from-logs", str(damaged_log), "--out", str(tmp_path / "r"), "--updates", "1",
            "--critic-warmup-updates", "1", "--bc-steps", "5", "--no-progress"]  # fmt: skip
    before = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "r").iterdir()}
    assert offline.main(argv) == 2
    err = capsys.readouterr().err
    assert "is not empty" in err and "--overwrite" in err and "--resume" not in err
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "r").iterdir()} == before
    (tmp_path / "r" / "notes.txt").write_text("mine")
    assert offline.main([*argv, "--overwrite"]) == 0  # replaces the run's files only
    assert (tmp_path / "r" / "notes.txt").read_text() == "mine"
    assert json.loads((tmp_path / "r" / "run.json").read_text())["learner_updates"] == 2


def test_collect_train_rounds(drive, tmp_path, capsys):
    """Round 0 logs the baseline (no behaviour frames), round 1 the exported round-0 policy
    exploring (behaviour frames), and trains on both rounds' logs."""
    from training import offline

    out = tmp_path / "iter"
    argv = ["--rounds", "2", "--cycle", str(drive["cycle"]), "--seeds", "5", "--out", str(out),
            "--updates", "3", "--critic-warmup-updates", "1", "--bc-steps", "20",
            "--max-periods", "120", "--no-progress"]  # fmt: skip
    assert offline.iterate_main(argv) == 0, capsys.readouterr().out
    m0 = json.loads((out / "round_0" / "logs" / "manifest.json").read_text())
    m1 = json.loads((out / "round_1" / "logs" / "manifest.json").read_text())
    assert m0["policy"] == "baseline" and m0["seeds"] == [5]
    assert m1["policy"] == str(out / "round_0" / "policy.onnx") and m1["seeds"] == [6]
    assert m1["policy_sha256"] == sha256_of(out / "round_0" / "policy.onnx")
    q0 = json.loads((out / "round_0" / "train" / "quality.json").read_text())
    q1 = json.loads((out / "round_1" / "train" / "quality.json").read_text())
    assert "logged" not in q0["behaviour_mu"] and q1["behaviour_mu"].get("logged", 0) > 0
    assert len(q1["files"]) == 2
    off = OnnxPolicy(out / "round_1" / "policy.onnx").metadata["offline"]
    assert {m["path"] for m in off["manifests"]} == {
        str(out / "round_0" / "logs" / "manifest.json"),
        str(out / "round_1" / "logs" / "manifest.json"),
    }
