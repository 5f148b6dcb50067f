"""The driver's hand on the eco-assist switch (EcoSwitches), as the plant's cab sends it.

The supervisor enters ACTIVE only on a rising edge of this switch, and after any hand-back it
stays out until the driver presses it again (docs/safety.md, "re-entry needs an edge"; like
openpilot, which needs re-engagement after a disengagement). A driver who switched eco-assist
on once and sees its lamp go out (the EcoStatus mode is no longer ACTIVE) may press it again
after a while: ``repress_after_s``. Off by default (the driver presses once, at
``enable_after_s``), so every closed-loop figure without it keeps its meaning; the fault matrix
turns it on so that a row's ACTIVE share and MPG show more than its first fault.

This is driver behaviour in the plant; the supervisor's re-entry rule is unchanged: each press
is a new rising edge it judges like the first one (healthy for ``entry_hold_s`` or ignored).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class EcoSwitchDriver:
    """Switch position per sim time, given what the eco lamp shows."""

    enable_after_s: float | None = 1.5
    """Sim time of the first press; None: the switch stays off all run."""
    repress_after_s: float | None = None
    """Press again once the lamp has been out this long (sim s) while the switch is on, and
    again this long after each press that did not bring it on; None: never."""
    release_s: float = 0.3
    """A press: the switch reads Off this long (3 EcoSwitches frames at 100 ms), then On."""
    presses: int = 0
    """Re-presses made (not counting the first)."""

    def __post_init__(self) -> None:
        for name in ("enable_after_s", "repress_after_s"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0 or None, got {v!r}")
        if self.repress_after_s is not None and not self.repress_after_s > self.release_s:
            raise ValueError(
                f"repress_after_s {self.repress_after_s!r} must exceed release_s {self.release_s}"
            )
        self._active = False
        self._dark_since: float | None = None
        self._release_until: float | None = None

    def lamp(self, active: bool) -> None:
        """The controller's latest EcoStatus: ACTIVE or not."""
        self._active = active

    def switch(self, t_s: float) -> bool:
        """The switch position at sim time ``t_s`` (called once per EcoSwitches frame)."""
        on_at = self.enable_after_s
        if on_at is None or t_s + 1e-9 < on_at:
            return False
        if self._release_until is not None:
            if t_s + 1e-9 < self._release_until:
                return False
            self._release_until = None
            self._dark_since = t_s  # wait a full interval before pressing again
            return True
        if self.repress_after_s is None or self._active:
            self._dark_since = None
            return True
        if self._dark_since is None:
            self._dark_since = t_s
        elif t_s - self._dark_since + 1e-9 >= self.repress_after_s:
            self.presses += 1
            self._release_until = t_s + self.release_s
            return False
        return True
