"""The ``ecoshift`` command: one explicit table of subcommands, each imported only when run.

Each entry names a ``module:function`` taking ``argv`` and returning an exit code, so a missing
optional dependency (torch for ``train``) breaks only the command that needs it, and
``ecoshift --help`` never imports plant_sim or training. ``--debug`` shows tracebacks; otherwise
a known error ends the command with one line on stderr and exit code 2, and any other exception
with one ``internal error`` line and exit code 1 (tests/test_cli_failures.py walks every command
with bad arguments, missing files and a missing bus and accepts neither a traceback nor an
internal error).
"""

from __future__ import annotations

import importlib
import sys

#: name -> (module:function, one-line help). Order is the order ``--help`` lists them.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": (
        "plant_sim.closed_loop:main",
        "closed loop: plant + controller processes on one bus, scored against the baseline",
    ),
    "plant": ("plant_sim.can_node:main", "the simulated truck as a CAN node (lockstep/real time)"),
    "controller": ("controller.run:main", "controller process: ONNX policy + safety supervisor"),
    "evaluate": ("plant_sim.evaluate:main", "evaluate controllers in process on drive cycles"),
    "train": ("training.train:main", "train MPO + Retrace in the simulator, or --from-logs LOG..."),
    "sweep": (
        "ecoshift.scale.sweep:main",
        "many train runs as Ray tasks (grid/list, resumable); results table + Pareto figure",
    ),
    "collect": (
        "training.collect:main",
        "drive plant + exploring controller on the bus; keep logs",
    ),
    "collect-train": (
        "training.offline:iterate_main",
        "rounds of collect, train from logs, export",
    ),
    "export": (
        "training.export:main",
        "policy file (ONNX + manifest) from a checkpoint; --c DIR: the actor as C99",
    ),
    "report": ("training.report:main", "Table 2 report: baseline, DP, RL A, RL B (Markdown + PNG)"),
    "decode": (
        "canlog.cli:decode_main",
        "decode CAN logs (candump/asc/blf/trc/csv, .gz) with a DBC to Parquet/CSV + summary",
    ),
    "plot": ("canlog.cli:plot_main", "plot decoded signals of a CAN log to a PNG"),
    "hub": ("controller.hub:main", "host a virtual CAN bus on 127.0.0.1 (python-can-remote)"),
    "faultbus": (
        "plant_sim.faultbus:main",
        "fault-injecting relay between two buses (drop, delay, reorder, bit flips, outages...)",
    ),
    "dbc": ("controller.dbc_info:main", "list the DBC's messages with J1939 IDs, rates, timeouts"),
    "bus-demo": ("controller.frames_demo:main", "two processes exchange and decode J1939 frames"),
}

_OPTIONAL = {
    "torch": "pip install 'ecoshift[train]'  (CPU: pip install torch==2.13.0)",
    "ray": "pip install 'ecoshift[scale]'  (pins ray)",
}


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = [
        "usage: ecoshift [--debug] COMMAND [ARGS...]",
        "",
        "Eco-driving powertrain control on CAN: plant simulator, controller, training, logs.",
        "",
        "commands:",
    ]
    lines += [f"  {n:<{width}}  {h}" for n, (_, h) in COMMANDS.items()]
    lines += ["", "Run 'ecoshift COMMAND --help' for a command's options."]
    return "\n".join(lines)


def _known_errors() -> tuple[type[BaseException], ...]:
    from controller.bus import BusError
    from controller.codec import CodecError
    from controller.layout import LayoutError

    return (BusError, CodecError, LayoutError, FileNotFoundError, PermissionError, ValueError)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    if debug:
        argv.remove("--debug")
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    target_override = None
    if name == "evaluate" and any(a == "--report" or a.startswith("--report=") for a in rest):
        # `ecoshift evaluate --report DIR` is the Table 2 report (training.report)
        rest = ["--out" if a == "--report" else a.replace("--report=", "--out=") for a in rest]
        target_override = "training.report:main"
    if name == "train" and any(a == "--from-logs" or a.startswith("--from-logs=") for a in rest):
        target_override = "training.offline:main"  # offline training from CAN logs
    if (
        name == "export"
        and any(a == "--c" or a.startswith("--c=") for a in rest)
        and not any(a == "--checkpoint" or a.startswith("--checkpoint=") for a in rest)
    ):
        target_override = "controller.c_export_cli:main"  # C from a policy file: no torch needed
    if name not in COMMANDS:
        print(f"ecoshift: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    target = target_override or COMMANDS[name][0]
    module_name, func_name = target.split(":")
    try:
        func = getattr(importlib.import_module(module_name), func_name)
    except ModuleNotFoundError as exc:
        hint = _OPTIONAL.get((exc.name or "").split(".")[0])
        if hint is None or debug:
            raise
        print(f"ecoshift {name}: needs {exc.name}: {hint}", file=sys.stderr)
        return 2
    try:
        return int(func(rest) or 0)
    except KeyboardInterrupt:
        return 130
    except _known_errors() as exc:
        if debug:
            raise
        print(f"ecoshift {name}: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # a bug or an error nobody anticipated: still one line, no traceback
        if debug:
            raise
        print(
            f"ecoshift {name}: internal error: {type(exc).__name__}: {exc} "
            "(run 'ecoshift --debug ...' for the traceback, and please report it)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
