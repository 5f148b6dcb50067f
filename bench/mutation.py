"""Operator mutation testing of the safety supervisor (and the actuation split), panda-style.

    python bench/mutation.py --workers 1 --out /tmp/mut   # every mutant
    python bench/mutation.py --sample 40 --seed 1         # a random sample
    python bench/mutation.py --list                       # the sites only
    python bench/mutation.py --sites controller/supervisor/shift.py:57   # the sites on a line
    python bench/mutation.py --rerun /tmp/mut/mutation.json              # that run's survivors

Each mutant swaps one operator in the target modules (``<``↔``<=``, ``>``↔``>=``, ``==``↔``!=``,
``and``↔``or``, ``+``↔``-``; docstrings and type annotations untouched), is written into a copy
of the ``controller`` package in a temporary directory that goes first on ``sys.path``, and
the supervisor's tests run against it (``pytest -x``: the first failure kills it; a mutant that
cannot even be imported counts as killed). The tests run in two tiers: the example tests
(``FAST_TESTS``, seconds) on every mutant, and the Hypothesis fuzz file (``SLOW_TESTS``, about
half a minute) only on the mutants the first tier leaves alive, so a survivor has met every test
that exercises the supervisor. Hypothesis runs derandomised and without its example database,
so a run is reproducible and no mutant's failing example is stored in the tree. Before the
mutants, a traced run maps each example test to the target lines it executes (a mutant runs only
the tests that execute its line), and the unmutated source (unparsed the same way) must pass.
Survivors are listed with file, line and the mutated source line; docs/safety.md says why each
remaining one is equivalent. Writes ``OUT/mutation.json`` and ``OUT/outcomes.jsonl``. Targets:
the supervisor (the single module ``controller/supervisor.py`` or the package
``controller/supervisor/``, whichever exists) and ``controller/actuation.py``.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FAST_TESTS = (
    "tests/controller/test_supervisor.py",
    "tests/controller/test_supervisor_boundaries.py",
    "tests/controller/test_supervisor_thresholds.py",
    "tests/controller/test_actuation.py",
)
SLOW_TESTS = ("tests/controller/test_supervisor_fuzz.py",)
TESTS = FAST_TESTS + SLOW_TESTS
PYTEST_FLAGS = (
    "-x", "-q", "-p", "no:cacheprovider", "-p", "no:randomly", "-p", "no:xdist",
    "-p", "no:benchmark", "-p", "_mutation_profile", "--assert=plain",
)  # fmt: skip
PROFILE_PLUGIN = """\
# Loaded with -p before the test modules: settings() built at their import inherit this.
import importlib.util
from pathlib import Path

from hypothesis import settings

# The mutant must be the package the tests import, not the checkout's: fail loudly otherwise.
_origin = Path(importlib.util.find_spec("controller").origin).resolve()
if Path(__file__).resolve().parent not in _origin.parents:
    raise SystemExit(f"mutation: tests would import {_origin}, not the mutant")

settings.register_profile("mutation", database=None, derandomize=True)
settings.load_profile("mutation")
"""
TRACE_PLUGIN = """\
# Which lines of the target modules each test runs (and which run outside any test: imports).
import json, os, sys, threading

import pytest

_targets = set(json.loads(os.environ["MUTATION_TARGETS"]))
_hits = {}
_current = "<outside>"


def _local(frame, event, arg):
    if event == "line":
        _hits.setdefault(_current, set()).add((frame.f_code.co_filename, frame.f_lineno))
    return _local


def _global(frame, event, arg):
    if _targets is not None and frame.f_code.co_filename in _targets:
        _hits.setdefault(_current, set()).add((frame.f_code.co_filename, frame.f_lineno))
        return _local
    return None


sys.settrace(_global)
threading.settrace(_global)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    global _current
    _current = item.nodeid
    yield
    _current = "<outside>"


def pytest_sessionfinish(session):
    sys.settrace(None)
    threading.settrace(None)
    out = {k: sorted(f"{f}:{n}" for f, n in v) for k, v in _hits.items()}
    with open(os.environ["MUTATION_TRACE_OUT"], "w") as fh:
        json.dump(out, fh)
"""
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
    end_line: int = 0
    """Last line of the mutated expression (a test that runs none of its lines cannot kill)."""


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
                    node.end_lineno or node.lineno,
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


def _pytest(tmp: str, tests: tuple[str, ...], timeout_s: float) -> tuple[bool, str]:
    """(failed, last output line) of one pytest run against the package copy in ``tmp``.

    Runs in a fork of this process, which has pytest, numpy and Hypothesis imported but never
    ``controller``: the child imports the mutant from ``tmp`` (first on ``sys.path``) without
    paying for an interpreter start per mutant. Its cwd is the copy too.
    """
    assert "controller" not in sys.modules, "the parent must not import the package it mutates"
    log = Path(tmp) / "pytest.out"
    args = [
        "--rootdir", str(ROOT), "-c", str(ROOT / "pyproject.toml"), *PYTEST_FLAGS,
        *(str(ROOT / t) for t in tests),
    ]  # fmt: skip
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the child: never returns
        rc = 3
        try:
            fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
            os.dup2(fd, 1)
            os.dup2(fd, 2)
            os.chdir(tmp)
            sys.path.insert(0, tmp)
            os.environ["PYTHONPATH"] = f"{tmp}{os.pathsep}{ROOT}"
            sys.dont_write_bytecode = True
            import pytest

            rc = int(pytest.main(args))
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(rc)
    deadline = time.monotonic() + timeout_s
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return True, "timeout (a hang is a detected change)"
        time.sleep(0.02)
    rc = os.waitstatus_to_exitcode(status)
    lines = log.read_text(errors="replace").strip().splitlines() if log.exists() else []
    return rc != 0, (lines or [f"exit {rc}"])[-1][:160]


def coverage_map(tests: tuple[str, ...], timeout_s: float) -> dict[str, set[str]]:
    """``{test node id: {"file:line", ...}}`` of the target modules, from one traced run of
    ``tests`` on the checkout; key ``<outside>``: lines run outside any test (imports)."""
    with tempfile.TemporaryDirectory(prefix="mutation-trace-") as tmp:
        (Path(tmp) / "_mutation_trace.py").write_text(TRACE_PLUGIN)
        out = Path(tmp) / "trace.json"
        env = {
            **os.environ,
            "PYTHONPATH": f"{tmp}{os.pathsep}{ROOT}",
            "MUTATION_TARGETS": json.dumps([str(t) for t in targets()]),
            "MUTATION_TRACE_OUT": str(out),
        }
        cmd = [
            sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:randomly",
            "-p", "no:xdist", "-p", "no:benchmark", "--assert=plain", "-p", "_mutation_trace",
            *tests,
        ]  # fmt: skip
        r = subprocess.run(
            cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout_s
        )
        if r.returncode != 0 or not out.exists():
            raise SystemExit(f"traced run failed: {r.stdout[-2000:]}{r.stderr[-2000:]}")
        raw = json.loads(out.read_text())
    root = f"{ROOT}{os.sep}"
    return {k: {x.removeprefix(root) for x in v} for k, v in raw.items()}


def tests_for(site: Site, cov: dict[str, set[str]], fast: tuple[str, ...]) -> tuple[str, ...]:
    """The tests that run a line of the mutated expression, the mutated module's own test file
    first; all of ``fast`` if a line also runs outside a test (module level: import time)."""
    lines = {f"{site.file}:{n}" for n in range(site.line, max(site.line, site.end_line) + 1)}
    ordered = _first_for(site, fast)
    if lines & cov.get("<outside>", set()):
        return ordered
    ids = [k for k, v in cov.items() if k != "<outside>" and lines & v]
    return tuple(i for t in ordered for i in ids if i.split("::", 1)[0] == t)


def _first_for(site: Site | None, tests: tuple[str, ...]) -> tuple[str, ...]:
    """The tests of the mutated module first (with ``-x``, a kill then costs the fewest tests)."""
    if site is None:
        return tests
    stem = Path(site.file).stem
    own = {f"test_{stem}", *(["test_supervisor_boundaries"] if stem == "limits" else [])}
    near = tuple(t for t in tests if Path(t).stem in own)
    return near + tuple(t for t in tests if t not in near)


def run_mutant(
    site: Site | None,
    timeout_s: float,
    fuzz: bool = True,
    fast: tuple[str, ...] = FAST_TESTS,
    cov: dict[str, set[str]] | None = None,
) -> Outcome:
    """Run the test tiers against one mutant (``site=None``: the unmutated, unparsed source).

    With ``cov`` (see :func:`coverage_map`) the example tier runs only the tests that execute
    the mutated line: the others cannot tell the mutant from the original."""
    t0 = time.monotonic()
    selected = _first_for(site, fast)
    if site is not None and cov is not None:
        selected = tests_for(site, cov, fast)
        if not selected:
            return Outcome(site, False, "fast: no test runs this line", time.monotonic() - t0)
    with tempfile.TemporaryDirectory(prefix="mutant-") as tmp:
        shutil.copytree(
            ROOT / "controller", Path(tmp) / "controller",
            ignore=shutil.ignore_patterns("__pycache__"),
        )  # fmt: skip
        (Path(tmp) / "_mutation_profile.py").write_text(PROFILE_PLUGIN)
        for f in targets() if site is None else [ROOT / site.file]:
            target = Path(tmp) / f.relative_to(ROOT)
            src = target.read_text()
            target.write_text(
                ast.unparse(ast.parse(src)) if site is None else mutate(src, site.index)
            )
        reason = ""
        tiers = [("fast", selected)] + [("fuzz", SLOW_TESTS)] * fuzz
        for tier, tests in tiers:
            failed, tail = _pytest(tmp, tests, timeout_s)
            reason = f"{tier}: {tail}"
            if failed:
                return Outcome(site, True, reason, time.monotonic() - t0)  # type: ignore[arg-type]
    return Outcome(site, False, reason, time.monotonic() - t0)  # type: ignore[arg-type]


def _select(all_sites: list[Site], specs: list[str]) -> list[Site]:
    """Sites matching ``file:line`` or ``file:line:col`` specs."""
    out = []
    for spec in specs:
        file, line, *col = spec.split(":")
        hit = [
            s for s in all_sites
            if s.file == file and s.line == int(line) and (not col or s.col == int(col[0]))
        ]  # fmt: skip
        if not hit:
            raise SystemExit(f"no mutable operator at {spec}")
        out += [s for s in hit if s not in out]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sample", type=int, help="run a random sample of N mutants")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--timeout", type=float, default=120.0, help="per pytest run (s)")
    p.add_argument("--list", action="store_true", help="list the sites and exit")
    p.add_argument("--sites", nargs="+", metavar="FILE:LINE[:COL]", help="only these sites")
    p.add_argument(
        "--no-fuzz",
        action="store_true",
        help="example tests only (a quick pass; re-run its survivors with the fuzz tier)",
    )
    p.add_argument("--tests", nargs="+", metavar="FILE", help="example tests instead of FAST_TESTS")
    p.add_argument(
        "--resume", action="store_true", help="keep the outcomes already in OUT/outcomes.jsonl"
    )
    p.add_argument("--rerun", type=Path, metavar="JSON", help="only that run's survivors")
    p.add_argument("--out", type=Path, default=Path("runs/mutation"))
    args = p.parse_args(argv)
    all_sites = sites(targets())
    if args.list:
        for s in all_sites:
            print(f"{s.file}:{s.line}:{s.col} {s.old} -> {s.new} in {s.function}")
        print(f"{len(all_sites)} sites")
        return 0
    fast = tuple(args.tests) if args.tests else FAST_TESTS
    chosen = all_sites
    if args.rerun:
        old = {
            (o["site"]["file"], o["site"]["index"])
            for o in json.loads(args.rerun.read_text())["survivors"]
        }
        chosen = [s for s in all_sites if (s.file, s.index) in old]
    if args.sites:
        chosen = _select(all_sites, args.sites)
    if args.sample and args.sample < len(chosen):
        chosen = random.Random(args.seed).sample(chosen, args.sample)
    import hypothesis  # noqa: F401  (imported once here; every forked test run reuses them)
    import numpy  # noqa: F401
    import pytest  # noqa: F401
    import tqdm as tqdm_module

    tqdm_module.tqdm.monitor_interval = 0  # no monitor thread in a process that forks
    args.out.mkdir(parents=True, exist_ok=True)
    cov_path = args.out / "coverage.json"
    if args.resume and cov_path.exists():
        cov = {k: set(v) for k, v in json.loads(cov_path.read_text()).items()}
    else:
        cov = coverage_map(fast, args.timeout * 5)
        cov_path.write_text(json.dumps({k: sorted(v) for k, v in cov.items()}))
    baseline = run_mutant(None, args.timeout, not args.no_fuzz, fast)
    if baseline.killed:
        print(f"the unmutated (unparsed) source fails its tests: {baseline.reason}")
        return 1

    outcomes = []
    log_path = args.out / "outcomes.jsonl"
    if args.resume and log_path.exists():
        for line in log_path.read_text().splitlines():
            o = json.loads(line)
            outcomes.append(Outcome(Site(**o["site"]), o["killed"], o["reason"], o["seconds"]))
        done = {(o.site.file, o.site.index) for o in outcomes}
        chosen = [s for s in chosen if (s.file, s.index) not in done]

    def one(site: Site) -> Outcome:
        return run_mutant(site, args.timeout, not args.no_fuzz, fast, cov)

    with log_path.open("a" if args.resume else "w") as log:  # one line per mutant, as they end
        if args.workers > 1:
            pool = ThreadPoolExecutor(args.workers)
            results = (f.result() for f in [pool.submit(one, s) for s in chosen])
        else:
            results = (one(s) for s in chosen)
        for o in tqdm_module.tqdm(results, total=len(chosen), desc="mutants", unit="mutant"):
            outcomes.append(o)
            log.write(json.dumps(asdict(o)) + "\n")
            log.flush()
    killed = sum(o.killed for o in outcomes)
    survivors = [o for o in outcomes if not o.killed]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "mutation.json").write_text(
        json.dumps(
            {
                "targets": [str(t.relative_to(ROOT)) for t in targets()],
                "tests": fast if args.no_fuzz else fast + SLOW_TESTS,
                "sites": len(all_sites),
                "run": len(outcomes),
                "killed": killed,
                "score": killed / len(outcomes) if outcomes else None,
                "survivors": [asdict(o) for o in survivors],
                "outcomes": [asdict(o) for o in outcomes],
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
