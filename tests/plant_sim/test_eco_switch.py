"""The driver's eco switch: one press by default, re-presses after a hand-back when asked."""

from __future__ import annotations

import itertools

import pytest

from plant_sim.eco_switch import EcoSwitchDriver
from plant_sim.node_loop import NodeConfig, NodeConfigError


def drive(d: EcoSwitchDriver, lamp, until_s: float, dt: float = 0.1) -> list[tuple[float, bool]]:
    """Switch positions every ``dt`` (an EcoSwitches frame) with ``lamp(t)`` shown."""
    out = []
    for k in range(round(until_s / dt) + 1):
        t = k * dt
        d.lamp(lamp(t))
        out.append((t, d.switch(t)))
    return out


def rising_edges(trace) -> list[float]:
    return [round(t, 3) for (_, a), (t, b) in itertools.pairwise(trace) if b and not a]


def test_default_presses_once_and_never_again():
    d = EcoSwitchDriver()
    trace = drive(d, lambda t: 2.0 <= t < 5.0, 60.0)  # engaged, then handed back for good
    assert rising_edges(trace) == [1.5]
    assert d.presses == 0 and trace[-1][1]


def test_repress_after_the_lamp_goes_out():
    d = EcoSwitchDriver(repress_after_s=5.0)
    # ACTIVE 2-10 s, handed back at 10 s; re-engages 0.5 s after the re-press's edge
    trace = drive(d, lambda t: 2.0 <= t < 10.0 or t >= 15.8, 40.0)
    assert rising_edges(trace) == [1.5, 15.3]  # off 15.0-15.2 (3 frames), on again at 15.3
    assert d.presses == 1


def test_repress_repeats_while_the_lamp_stays_out():
    d = EcoSwitchDriver(repress_after_s=5.0)
    trace = drive(d, lambda t: False, 30.0)  # never engages (e.g. entry conditions never hold)
    # 1.5 on; dark from 1.5: press at 6.5 (on at 6.8), 11.8, 16.8 (+0.3) ...
    assert rising_edges(trace)[:4] == [1.5, 6.8, 12.1, 17.4]
    assert d.presses == 5


def test_switch_off_and_bad_values():
    assert not any(s for _, s in drive(EcoSwitchDriver(None, 5.0), lambda t: False, 20.0))
    with pytest.raises(ValueError):
        EcoSwitchDriver(repress_after_s=0.2)
    with pytest.raises(NodeConfigError):
        NodeConfig(eco_repress_after_s=0.0)
