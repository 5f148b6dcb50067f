"""Time-series PNG of decoded signals (matplotlib, Agg backend, imported only here).

One panel per signal (or, with ``overlay``, one per unit); y labels carry the unit, x is seconds
since the first plotted frame. J1939 not-available / error values are gaps in the line, not
8191.875 rpm. Frames of one message from several source addresses are drawn as separate lines.
Long series are reduced to a min/max envelope per pixel column so a 10-million-frame log still
plots in seconds and no spike disappears.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from canlog.decoded import MessageTable

MAX_POINTS = 200_000


@dataclass(frozen=True)
class SignalRef:
    message: str
    signal: str
    unit: str

    @property
    def label(self) -> str:
        return f"{self.message}.{self.signal}"


def resolve_signals(names: list[str], decoders) -> list[SignalRef]:
    """``Signal`` or ``Message.Signal`` -> references; errors name the candidates."""
    by_signal: dict[str, list[SignalRef]] = {}
    by_full: dict[str, SignalRef] = {}
    for d in decoders:
        for s in d.signals:
            ref = SignalRef(d.name, s.name, s.unit)
            by_signal.setdefault(s.name, []).append(ref)
            by_full[ref.label] = ref
    out = []
    for name in names:
        if name in by_full:
            out.append(by_full[name])
            continue
        found = by_signal.get(name, [])
        if len(found) == 1:
            out.append(found[0])
        elif found:
            options = ", ".join(r.label for r in found)
            raise ValueError(f"signal {name!r} is in several messages: use one of {options}")
        else:
            lower = name.lower().split(".")[-1]
            close = sorted(k for k in by_full if lower in k.lower())[:8]
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            raise ValueError(f"signal {name!r} is not in the DBC{hint}")
    return out


def _envelope(t: np.ndarray, y: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Min/max per time bin (NaN-aware), as a line through both: keeps spikes and gaps."""
    if t.shape[0] <= MAX_POINTS:
        return t, y
    edges = np.linspace(t[0], t[-1], bins + 1)
    which = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, bins - 1)
    finite = np.isfinite(y)
    lo = np.full(bins, np.inf)
    hi = np.full(bins, -np.inf)
    np.minimum.at(lo, which[finite], y[finite])
    np.maximum.at(hi, which[finite], y[finite])
    empty = ~np.isfinite(lo)
    lo[empty] = np.nan
    hi[empty] = np.nan
    mid = (edges[:-1] + edges[1:]) / 2
    tt = np.repeat(mid, 2)
    yy = np.empty(2 * bins)
    yy[0::2] = lo
    yy[1::2] = hi
    return tt, yy


def plot_signals(
    tables: dict[str, MessageTable],
    refs: list[SignalRef],
    out: str | Path,
    overlay: bool = False,
    start_s: float | None = None,
    end_s: float | None = None,
    title: str | None = None,
) -> Path:
    """Write the PNG; raises ValueError if none of the signals has a single value."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t0 = None
    for ref in refs:
        tab = tables.get(ref.message)
        if tab is not None and len(tab):
            first = float(tab.timestamp_s[0])
            t0 = first if t0 is None else min(t0, first)
    if t0 is None:
        missing = ", ".join(r.label for r in refs)
        raise ValueError(f"no frames of {missing} in the log")
    groups: list[list[SignalRef]] = []
    if overlay:
        units: dict[str, list[SignalRef]] = {}
        for ref in refs:
            units.setdefault(ref.unit, []).append(ref)
        groups = list(units.values())
    else:
        groups = [[r] for r in refs]
    fig, axes = plt.subplots(
        len(groups), 1, sharex=True, figsize=(11, 2.2 + 2.0 * len(groups)), squeeze=False
    )
    plotted = 0
    for ax, group in zip(axes[:, 0], groups):
        for ref in group:
            tab = tables.get(ref.message)
            if tab is None or not len(tab):
                ax.plot([], [], label=f"{ref.label} (no frames)")
                continue
            t = tab.timestamp_s - t0
            y = tab.as_float(ref.signal)
            keep = np.ones(t.shape[0], bool)
            if start_s is not None:
                keep &= t >= start_s
            if end_s is not None:
                keep &= t <= end_s
            sas = [None]
            if tab.source_address is not None and np.unique(tab.source_address).shape[0] > 1:
                sas = np.unique(tab.source_address).tolist()
            for sa in sas:
                sel = keep if sa is None else keep & (tab.source_address == sa)
                tt, yy = _envelope(t[sel], y[sel], 4000)
                label = ref.label if sa is None else f"{ref.label} SA 0x{sa:02X}"
                nulls = int(np.count_nonzero(~np.isfinite(y[sel])))
                if nulls:
                    label += f" ({nulls} not available)"
                ax.plot(tt, yy, lw=0.9, label=label)
                plotted += int(np.count_nonzero(np.isfinite(yy)))
        unit = group[0].unit
        if overlay:
            ax.set_ylabel(f"[{unit}]" if unit else "[-]")
        else:
            ax.set_ylabel(f"{group[0].signal}\n[{unit}]" if unit else f"{group[0].signal}\n[-]")
        ax.grid(True, alpha=0.3)
        _legend(ax)
    axes[-1, 0].set_xlabel("time since first frame [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    if not plotted:
        raise ValueError(
            "every value of " + ", ".join(r.label for r in refs) + " is not available / error"
        )
    return out


LEGEND_MAX = 10
"""Legend entries per panel: a log with frames from hundreds of source addresses (one line
each) would otherwise get a legend taller than the figure."""


def _legend(ax) -> None:
    handles, labels = ax.get_legend_handles_labels()
    if len(handles) > LEGEND_MAX:
        from matplotlib.lines import Line2D

        more = len(handles) - (LEGEND_MAX - 1)
        handles = [*handles[: LEGEND_MAX - 1], Line2D([], [], ls="none")]
        labels = [*labels[: LEGEND_MAX - 1], f"... and {more} more lines"]
    ax.legend(handles, labels, loc="upper right", fontsize=8)
