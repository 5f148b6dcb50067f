"""Size limits from issue 15: the ECU package stays readable in one sitting.

No module in ``controller/`` over 600 lines, and no function in the supervisor over 120 lines
(the mode functions are a few dozen each). Static (``ast``), fast.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_MODULE_LINES = 600
MAX_SUPERVISOR_FUNCTION_LINES = 120


def long_modules(folder: Path, limit: int) -> list[str]:
    out = []
    for p in sorted(folder.rglob("*.py")):
        n = len(p.read_text(encoding="utf-8").splitlines())
        if n > limit:
            out.append(f"{p.relative_to(folder.parent)}: {n} lines")
    return out


def long_functions(folder: Path, limit: int) -> list[str]:
    out = []
    for p in sorted(folder.rglob("*.py")):
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > limit:
                    out.append(f"{p.name}:{node.lineno} {node.name}: {n} lines")
    return out


def test_no_controller_module_over_600_lines():
    assert long_modules(ROOT / "controller", MAX_MODULE_LINES) == []


def test_no_supervisor_function_over_120_lines():
    assert long_functions(ROOT / "controller" / "supervisor", MAX_SUPERVISOR_FUNCTION_LINES) == []


def test_the_size_checks_can_fail(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    body = "\n".join(f"    x{i} = {i}" for i in range(130))
    (pkg / "big.py").write_text(f"def f():\n{body}\n", encoding="utf-8")
    assert long_modules(pkg, 100) == ["pkg/big.py: 131 lines"]
    assert long_functions(pkg, 120) == ["big.py:1 f: 131 lines"]
