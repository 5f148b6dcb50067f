"""``ecoshift export --c DIR --policy P.onnx [--int8]``: write the C, build it, compare it.

The command line of :mod:`controller.c_export` (which only renders the source) and
:mod:`controller.c_runtime` (which builds and runs it), kept apart so neither imports the other's
user.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from controller.c_export import CFLAGS_CHECK, CExportError, CExportReport, export_c
from controller.c_runtime import BuildError, CompilerMissing, compare_with_onnxruntime


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ecoshift export --c",
        description=(
            "Write the actor of a policy file as dependency-free C99 (ecoshift_policy.c/.h). "
            "Needs no torch; with a C compiler on PATH the build is checked with "
            f"`cc {' '.join(CFLAGS_CHECK)}` and compared with onnxruntime."
        ),
    )
    p.add_argument("--c", required=True, type=Path, metavar="DIR", help="output directory")
    p.add_argument(
        "--policy", required=True, type=Path, help="policy file P.onnx (with P.manifest.json)"
    )
    p.add_argument("--int8", action="store_true", help="int8 weights, per-output-channel scales")
    p.add_argument(
        "--check-states",
        type=int,
        default=10_000,
        help="random states compared with onnxruntime after the build (0: no check)",
    )
    return p


def report_lines(rep: CExportReport, acc: dict | None) -> list[str]:
    """Human-readable export summary (also used by training.export for --checkpoint --c)."""
    kind = "int8 (per-channel)" if rep.int8 else "float32"
    lines = [
        f"wrote {rep.source} and {rep.header}: {kind}, {rep.num_weights} parameters, "
        f"{rep.weight_bytes / 1024:.1f} KiB of constants, policy sha256 {rep.sha256}"
    ]
    if acc is not None:
        lines.append(
            f"  built with cc {' '.join(CFLAGS_CHECK)}: warning-free; vs onnxruntime on "
            f"{acc['states']} random states:"
        )
        lines.append(
            f"    torque mean max abs diff {acc['torque_mean/max_abs_diff']:.3e} "
            f"(max rel {acc['torque_mean/max_rel_diff']:.3e}), "
            f"std max abs diff {acc['torque_std/max_abs_diff']:.3e}"
        )
        lines.append(
            f"    gear probs max abs diff {acc['gear_probs/max_abs_diff']:.3e}; "
            f"gear command disagreements {acc['gear_cmd/disagreements']} "
            f"({acc['gear_cmd/disagreements_clear']} where the top two probabilities differ "
            "by > 1e-4)"
        )
    return lines


def check_and_report(rep: CExportReport, policy: Path, states: int) -> list[str]:
    """Build the exported source with the strict flags and compare it with onnxruntime."""
    if states <= 0:
        return report_lines(rep, None)
    try:
        acc = compare_with_onnxruntime(policy, rep.source.parent, states=states)
    except CompilerMissing as exc:
        return [*report_lines(rep, None), f"  not built: {exc}"]
    except BuildError as exc:
        raise CExportError(str(exc)) from exc
    return report_lines(rep, acc)


def main(argv: list[str] | None = None) -> int:
    """``ecoshift export --c DIR --policy P.onnx [--int8]``."""
    args = build_parser().parse_args(argv)
    try:
        rep = export_c(args.policy, args.c, int8=args.int8)
        lines = check_and_report(rep, args.policy, args.check_states)
    except CExportError as exc:
        print(f"ecoshift export: error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
