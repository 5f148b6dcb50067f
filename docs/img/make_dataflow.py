"""Draw docs/img/control_period_dataflow.png: one control period of the controller.

python docs/img/make_dataflow.py
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

OUT = Path(__file__).with_name("control_period_dataflow.png")

# (label, what it is, where it lives), in the order of one period
STAGES = [
    ("frames in", "EEC1/2/3, ETC1/2, EBC1,\nLFE1, ACCS, EC1 (BAM),\nCCVS1 last (trigger)",
     "controller/bus.py"),
    ("codec", "ID → layout, bits → value;\nN/A, error, length,\ncounter, checksum",
     "controller/codec.py"),
    ("signals", "Reading(value, age,\nstatus) per signal,\nframe health per PGN",
     "run.py BusInputs"),
    ("observation", "s = [V_e, A_e, A_des, n_g]\n(pedals → A_des)\n+ gear mask",
     "controller/pipeline.py"),
    ("actor", "ONNX actor\n(onnxruntime),\nor the baseline", "controller/policy.py"),
    ("proposal", "wheel torque → engine %\n+ XBR decel;\ngear u_g ∈ {−1, 0, +1}",
     "controller/actuation.py"),
    ("supervisor", "signal checks, envelope,\nshift interlocks, modes\n(pure step function)",
     "controller/supervisor/"),
    ("command", "override mode, torque %,\nXBR m/s², gear request,\ncauses",
     "supervisor.Command"),
    ("frames out", "TSC1 (every 10 ms),\nXBR, TC1, EcoStatus\n(= commands complete)",
     "run.py CommandEncoder"),
]  # fmt: skip


def main(out: Path = OUT) -> None:
    """Draw the loop as a U: the top row left to right, the bottom row right to left."""
    fig, ax = plt.subplots(figsize=(14, 6.4), dpi=110)
    ax.set_xlim(0, 14)
    ax.set_ylim(0, 6.4)
    ax.axis("off")
    w, h, dx = 2.4, 1.9, 2.75
    top = [(0.15 + i * dx, 3.7) for i in range(5)]
    bottom = [(0.15 + i * dx, 0.6) for i in (4, 3, 2, 1)]
    pos = top + bottom
    colours = ["#d9e8f5"] * 2 + ["#e4f2dc"] * 2 + ["#fbe6c8"] * 2 + ["#f6d4d4"] * 2 + ["#d9e8f5"]
    for (label, what, where), (x, y), c in zip(STAGES, pos, colours):
        ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.04", fc=c, ec="#333"))
        ax.text(x + w / 2, y + h - 0.27, label, ha="center", va="center", fontsize=12,
                weight="bold")  # fmt: skip
        ax.text(x + w / 2, y + h / 2 - 0.08, what, ha="center", va="center", fontsize=8.3)
        ax.text(x + w / 2, y + 0.2, where, ha="center", va="center", fontsize=7.6,
                family="monospace", color="#223")  # fmt: skip
    for i in range(len(pos) - 1):
        (x0, y0), (x1, y1) = pos[i], pos[i + 1]
        if y0 == y1:
            a = (x0 + w, y0 + h / 2) if x1 > x0 else (x0, y0 + h / 2)
            b = (x1, y1 + h / 2) if x1 > x0 else (x1 + w, y1 + h / 2)
        else:
            a, b = (x0 + w / 2, y0), (x1 + w / 2, y1 + h)
        arrow = FancyArrowPatch(a, b, arrowstyle="-|>", mutation_scale=16, lw=1.6, color="#333")
        ax.add_patch(arrow)
    # the bus closes the loop: frames out reach the plant, whose next burst is frames in
    xo, yo = pos[-1][0], pos[-1][1] + h / 2
    xi = pos[0][0] + w / 2
    ax.plot([xo, xi], [yo, yo], ls="--", lw=1.2, color="#777")
    back = FancyArrowPatch((xi, yo), (xi, pos[0][1]), arrowstyle="-|>", mutation_scale=16,
                           lw=1.2, ls="--", color="#777")  # fmt: skip
    ax.add_patch(back)
    ax.text(xi + 0.1, 3.1, "CAN bus: the plant (or truck)\napplies the commands, steps,\n"
            "sends the next burst", fontsize=8, color="#555", va="center")  # fmt: skip
    ax.text(7, 6.2, "One control period (0.1 s) of the controller: frames → … → frames",
            ha="center", fontsize=13, weight="bold")  # fmt: skip
    ax.text(7, 0.15, "blue: CAN layer · green: inputs · orange: policy · red: safety.  "
            "In process (ecoshift evaluate) the same chain runs without a transport: "
            "plant_sim/pipeline_eval.py.", ha="center", fontsize=8.5, color="#444")  # fmt: skip
    fig.savefig(out, bbox_inches="tight")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
