"""Operator mutation testing of the safety supervisor (and the actuation split), panda-style.

    python bench/mutation.py                       # every mutant, 2 workers
    python bench/mutation.py --sample 40 --seed 1  # a random sample
    python bench/mutation.py --list                # the sites only

Each mutant swaps one operator in the target modules (``<``↔``<=``, ``>``↔``>=``, ``==``↔``!=``,
``and``↔``or``, ``+``↔``-``; docstrings and type annotations untouched), is written into a copy
of the ``controller`` package in a temporary directory that goes first on ``PYTHONPATH``, and
the supervisor's tests run against it (``pytest -x``: the first failure kills it; a mutant that
cannot even be imported counts as killed). Survivors are listed with file, line and the mutated
source line; docs/safety.md says why each remaining one is equivalent. Writes
``OUT/mutation.json``. Targets: the supervisor (the single module ``controller/supervisor.py``
or the package ``controller/supervisor/``, whichever exists) and ``controller/actuation.py``.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TESTS = ("tests/controller/test_supervisor.py", "tests/controller/test_actuation.py")
SWAPS = {
    ast.Lt: ast.LtE,
    ast.LtE: ast.Lt,
    ast.Gt: ast.GtE,
    ast.GtE: ast.Gt,
    ast.Eq: ast.NotEq,
    ast.NotEq: ast.Eq,
    ast.And: ast.Or,
    ast.Or: ast.And,
    ast.Add: ast.Sub,
    ast.Sub: ast.Add,
}
SYMBOL = {
    ast.Lt: "<", ast.LtE: "<=", ast.Gt: ">", ast.GtE: ">=", ast.Eq: "==", ast.NotEq: "!=",
    ast.And: "and", ast.Or: "or", ast.Add: "+", ast.Sub: "-",
}  # fmt: skip


@dataclass(frozen=True)
class Site:
    file: str
    index: int
    """The n-th mutable operator of the file in ``ast.walk`` order."""
    line: int
    col: int
    old: str
    new: str
    function: str


@dataclass
class Outcome:
    site: Site
    killed: bool
    reason: str
    seconds: float


def targets() -> list[Path]:
    pkg = ROOT / "controller" / "supervisor"
    sup = sorted(pkg.glob("*.py")) if pkg.is_dir() else [ROOT / "controller" / "supervisor.py"]
    return [*sup, ROOT / "controller" / "actuation.py"]


def _annotation_nodes(tree: ast.AST) -> set[int]:
    """ids of nodes inside annotations (``int | None`` is not code to mutate)."""
    out: set[int] = set()
    for node in ast.walk(tree):
        anns = []
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            anns.append(node.returns)
            a = node.args
            anns += [x.annotation for x in (*a.posonlyargs, *a.args, *a.kwonlyargs)]
            anns += [a.vararg.annotation if a.vararg else None]
            anns += [a.kwarg.annotation if a.kwarg else None]
        elif isinstance(node, ast.AnnAssign):
            anns.append(node.annotation)
        for ann in anns:
            if ann is not None:
                out |= {id(n) for n in ast.walk(ann)}
    return out


def _mutable(tree: ast.AST):
    """(node, operator position, old op type) in a fixed order."""
    skip = _annotation_nodes(tree)
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Compare):
            for k, op in enumerate(node.ops):
                if type(op) in SWAPS:
                    yield node, k, type(op)
        elif isinstance(node, ast.BoolOp) or (
            isinstance(node, ast.BinOp) and type(node.op) in SWAPS
        ):
            yield node, None, type(node.op)


def _functions(tree: ast.AST) -> dict[int, str]:
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            for child in ast.walk(node):
                out.setdefault(id(child), node.name)
    # innermost wins: walk again, overwriting with deeper definitions
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for child in ast.walk(node):
                out[id(child)] = node.name
    return out


def sites(files: list[Path]) -> list[Site]:
    out = []
    for f in files:
        tree = ast.parse(f.read_text())
        names = _functions(tree)
        for i, (node, _k, op) in enumerate(_mutable(tree)):
            out.append(
                Site(
                    str(f.relative_to(ROOT)),
                    i,
                    node.lineno,
                    node.col_offset,
                    SYMBOL[op],
                    SYMBOL[SWAPS[op]],
                    names.get(id(node), "<module>"),
                )
            )
    return out


def mutate(source: str, index: int) -> str:
    tree = ast.parse(source)
    for i, (node, k, op) in enumerate(_mutable(tree)):
        if i == index:
            if k is None:
                node.op = SWAPS[op]()
            else:
                node.ops[k] = SWAPS[op]()
            return ast.unparse(tree)
    raise IndexError(index)


def run_mutant(site: Site, timeout_s: float) -> Outcome:
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="mutant-") as tmp:
        shutil.copytree(
            ROOT / "controller", Path(tmp) / "controller",
            ignore=shutil.ignore_patterns("__pycache__"),
        )  # fmt: skip
        target = Path(tmp) / site.file
        target.write_text(mutate(target.read_text(), site.index))
        env = {
            **os.environ,
            "PYTHONPATH": f"{tmp}{os.pathsep}{ROOT}",
            "PYTHONDONTWRITEBYTECODE": "1",
        }
        cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *TESTS]
        try:
            r = subprocess.run(
                cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout_s
            )
        except subprocess.TimeoutExpired:
            return Outcome(site, True, "timeout (a hang is a detected change)", timeout_s)
    tail = (r.stdout.strip().splitlines() or [""])[-1]
    return Outcome(site, r.returncode != 0, tail[:160], time.monotonic() - t0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sample", type=int, help="run a random sample of N mutants")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--timeout", type=float, default=300.0, help="per mutant (s)")
    p.add_argument("--list", action="store_true", help="list the sites and exit")
    p.add_argument("--out", type=Path, default=Path("runs/mutation"))
    args = p.parse_args(argv)
    all_sites = sites(targets())
    if args.list:
        for s in all_sites:
            print(f"{s.file}:{s.line}:{s.col} {s.old} -> {s.new} in {s.function}")
        print(f"{len(all_sites)} sites")
        return 0
    chosen = all_sites
    if args.sample and args.sample < len(all_sites):
        chosen = random.Random(args.seed).sample(all_sites, args.sample)
    from tqdm import tqdm

    outcomes = []
    with ThreadPoolExecutor(args.workers) as pool:
        futures = [pool.submit(run_mutant, s, args.timeout) for s in chosen]
        for f in tqdm(futures, desc="mutants", unit="mutant"):
            outcomes.append(f.result())
    killed = sum(o.killed for o in outcomes)
    survivors = [o for o in outcomes if not o.killed]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "mutation.json").write_text(
        json.dumps(
            {
                "targets": [str(t.relative_to(ROOT)) for t in targets()],
                "tests": TESTS,
                "sites": len(all_sites),
                "run": len(outcomes),
                "killed": killed,
                "score": killed / len(outcomes) if outcomes else None,
                "survivors": [asdict(o) for o in survivors],
            },
            indent=2,
        )
    )
    where = ", ".join(str(t.relative_to(ROOT)) for t in targets())
    score = killed / max(1, len(outcomes))
    print(
        f"{killed} of {len(outcomes)} mutants killed ({score:.1%}); "
        f"{len(all_sites)} sites in {where}"
    )
    for o in survivors:
        src = (ROOT / o.site.file).read_text().splitlines()[o.site.line - 1].strip()
        print(f"survived: {o.site.file}:{o.site.line} {o.site.old} -> {o.site.new} "
              f"in {o.site.function}: {src}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
