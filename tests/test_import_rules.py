"""The dependency rules of the source tree (docs/architecture.md), checked statically.

Parses every module of the five packages with ``ast`` (nothing is imported, so it takes well
under a second) and fails when:

* ``controller/`` imports ``plant_sim``, ``training``, ``canlog`` or ``ecoshift`` (what goes to
  an ECU must not need the simulator, the learner, the log decoder or the CLI);
* ``plant_sim/`` imports ``training``; ``canlog/`` imports ``plant_sim`` or ``training``;
  nothing but ``ecoshift/`` imports ``ecoshift`` (the CLI front end is a leaf), except a
  function-level import of ``ecoshift.scale`` (the optional Ray paths of ``--ray``) outside
  ``controller/``;
* anything outside ``training/`` imports ``torch`` (or ``stable_baselines3``, which needs it);
* the modules of one package import each other in a circle.

Function-level (lazy) imports: they count for the package rules above (a lazy ``import torch``
in ``controller/`` would still need torch on the ECU). For circles, only module-level imports
count (including those under ``try:`` or ``if``, excluding ``if TYPE_CHECKING:``): a lazy
import runs after both modules are fully loaded, so it cannot hit a half-initialised module,
and it is how a deliberate back reference (a CLI table, an optional report) is written.
Circles that exist only through lazy imports are found separately (:func:`lazy_circles`) and
``test_no_lazy_circle_either`` keeps the tree free of them too (on the tree before issue 15 it
finds ``plant_sim.can_node -> evaluate -> pipeline_eval -> can_node``); drop that one test if a
deliberate lazy back reference is ever needed.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("controller", "plant_sim", "training", "canlog", "ecoshift")

#: package -> top-level names it must not import
FORBIDDEN: dict[str, frozenset[str]] = {
    "controller": frozenset({"plant_sim", "training", "canlog", "ecoshift"}),
    "plant_sim": frozenset({"training", "ecoshift"}),
    "canlog": frozenset({"plant_sim", "training", "ecoshift"}),
    "training": frozenset({"ecoshift"}),
}
#: top-level modules only ``training/`` may import
TRAINING_ONLY = frozenset({"torch", "stable_baselines3", "sb3_contrib"})


@dataclass(frozen=True)
class Import:
    """One import statement's target, as an absolute dotted name."""

    importer: str
    target: str
    line: int
    lazy: bool  # inside a function (or method) body


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def imports_of(root: Path, path: Path, known: set[str]) -> list[Import]:
    """Every import in ``path``, resolved to absolute names (``from a import b`` is ``a.b`` when
    that is a module of the tree, else ``a``)."""
    name = module_name(root, path)
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rpartition(".")[0]
    out: list[Import] = []

    def visit(node: ast.AST, lazy: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child.test):
                for sub in child.orelse:
                    visit_stmt(sub, lazy)
                continue
            visit_stmt(child, lazy)

    def visit_stmt(child: ast.AST, lazy: bool) -> None:
        if isinstance(child, ast.Import):
            for alias in child.names:
                out.append(Import(name, alias.name, child.lineno, lazy))
        elif isinstance(child, ast.ImportFrom):
            if child.level:
                base_parts = package.split(".")
                if child.level > 1:
                    base_parts = base_parts[: len(base_parts) - (child.level - 1)]
                base = ".".join(base_parts + ([child.module] if child.module else []))
            else:
                base = child.module or ""
            for alias in child.names:
                full = f"{base}.{alias.name}"
                out.append(Import(name, full if full in known else base, child.lineno, lazy))
        elif isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            visit(child, True)
        else:
            visit(child, lazy)

    visit(ast.parse(path.read_text(encoding="utf-8"), str(path)), False)
    return out


def scan(root: Path, packages: tuple[str, ...] = PACKAGES) -> list[Import]:
    files = [p for pkg in packages for p in sorted((root / pkg).rglob("*.py"))]
    known = {module_name(root, p) for p in files}
    return [imp for p in files for imp in imports_of(root, p, known)]


def rule_violations(imports: list[Import]) -> list[str]:
    """Package-rule and torch-rule breaches (lazy imports included)."""
    out = []
    for imp in imports:
        pkg, top = imp.importer.split(".")[0], imp.target.split(".")[0]
        where = f"{imp.importer} line {imp.line}{' (lazy)' if imp.lazy else ''}"
        ray_path = imp.lazy and imp.target.startswith("ecoshift.scale") and pkg != "controller"
        if top in FORBIDDEN.get(pkg, ()) and not ray_path:
            out.append(f"{where}: {pkg}/ must not import {top} (imports {imp.target})")
        if top in TRAINING_ONLY and pkg != "training":
            out.append(f"{where}: {top} is imported only inside training/ (imports {imp.target})")
    return out


def _circles(imports: list[Import], lazy: bool) -> list[list[str]]:
    """Circles among the modules of one package (Tarjan's strongly connected components)."""
    graph: dict[str, set[str]] = {}
    for imp in imports:
        if imp.lazy and not lazy:
            continue
        a, b = imp.importer, imp.target
        if a.split(".")[0] != b.split(".")[0] or a == b:
            continue
        graph.setdefault(a, set()).add(b)
        graph.setdefault(b, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def strongconnect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    return found


def module_level_circles(imports: list[Import]) -> list[list[str]]:
    return _circles(imports, lazy=False)


def lazy_circles(imports: list[Import]) -> list[list[str]]:
    """Circles that exist only through function-level imports."""
    strict = {tuple(c) for c in module_level_circles(imports)}
    return [c for c in _circles(imports, lazy=True) if tuple(c) not in strict]


# --- the rules on the tree ----------------------------------------------------------------------

IMPORTS = scan(ROOT)


def test_the_scan_sees_the_tree():
    names = {imp.importer for imp in IMPORTS}
    assert {"controller.supervisor.machine", "plant_sim.can_node", "training.learner"} <= names
    assert any(i.target == "torch" for i in IMPORTS)  # training/ does import torch


def test_package_and_torch_rules_hold():
    assert rule_violations(IMPORTS) == []


def test_no_import_circle_inside_a_package():
    assert module_level_circles(IMPORTS) == []


def test_no_lazy_circle_either():
    assert lazy_circles(IMPORTS) == [], "circle through function-level imports"


# --- the checker can fail --------------------------------------------------------------------


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text, encoding="utf-8")
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir(exist_ok=True)
        (tmp_path / pkg / "__init__.py").touch()
    return tmp_path


@pytest.mark.parametrize(
    ("rel", "text", "expected"),
    [
        (
            "controller/bad.py",
            "import plant_sim.vehicle\n",
            "controller/ must not import plant_sim",
        ),
        ("controller/bad.py", "from training import learner\n", "must not import training"),
        ("controller/bad.py", "def f():\n    import canlog\n", "(lazy): controller/ must not"),
        ("controller/bad.py", "from ecoshift.cli import main\n", "must not import ecoshift"),
        ("plant_sim/bad.py", "from training.config import X\n", "plant_sim/ must not import"),
        ("plant_sim/bad.py", "import torch.nn as nn\n", "torch is imported only inside"),
        ("canlog/bad.py", "def f():\n    import torch\n", "torch is imported only inside"),
    ],
)
def test_rule_checker_reports_a_violating_file(tmp_path, rel, text, expected):
    root = _tree(tmp_path, {rel: text})
    found = rule_violations(scan(root))
    assert len(found) == 1 and expected in found[0], found


def test_rule_checker_allows_what_is_allowed(tmp_path):
    root = _tree(
        tmp_path,
        {
            "training/ok.py": "import torch\nfrom plant_sim import env\nimport controller\n",
            "plant_sim/ok.py": "from controller.codec import Codec\n",
            "canlog/ok.py": "from controller import layout\n",
            "controller/ok.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
            "    import plant_sim\n",
        },
    )
    assert rule_violations(scan(root)) == []


def test_circle_checker_finds_a_circle_and_tells_lazy_ones_apart(tmp_path):
    root = _tree(
        tmp_path,
        {
            "plant_sim/a.py": "from plant_sim.b import X\n",
            "plant_sim/b.py": "from . import c\n",
            "plant_sim/c.py": "import plant_sim.a\n",
            "canlog/x.py": "from canlog import y\n",
            "canlog/y.py": "def f():\n    from canlog.x import g\n",
        },
    )
    imports = scan(root)
    assert module_level_circles(imports) == [["plant_sim.a", "plant_sim.b", "plant_sim.c"]]
    assert lazy_circles(imports) == [["canlog.x", "canlog.y"]]
