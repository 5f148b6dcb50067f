"""Repository contracts: README and CI agree, the controller never imports torch, the CLI table."""

from __future__ import annotations

import importlib.util
import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import controller
from ecoshift.cli import COMMANDS

ROOT = Path(__file__).parents[1]


def _ci_test_command() -> str:
    lines = [
        ln.strip()
        for ln in (ROOT / ".ci" / "run").read_text().splitlines()
        if "pip install" in ln and "pytest" in ln and not ln.strip().startswith("#")
    ]
    assert len(lines) == 1, lines
    return lines[0]


def test_ci_runs_exactly_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    quick = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```(?:bash|sh)?\n(.*?)```", quick, flags=re.S)
    commands = [
        ln.strip() for b in blocks for ln in b.splitlines() if ln.strip() and not ln.startswith("#")
    ]
    assert _ci_test_command() in commands
    assert len(commands) == 2, f"the quick start has exactly two commands, found {commands}"


def test_controller_never_imports_torch():
    names = [m.name for m in pkgutil.walk_packages(controller.__path__, "controller.")]
    code = (
        "import importlib, sys\n"
        f"for n in {names!r}:\n"
        "    importlib.import_module(n)\n"
        "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.')\n"
        "             or m.split('.')[0] in ('plant_sim', 'training'))\n"
        "print(bad)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
    assert len(names) >= 8


def test_every_cli_command_resolves():
    for name, (target, help_text) in COMMANDS.items():
        module, func = target.split(":")
        if module.startswith("training"):
            continue  # needs the optional torch extra; checked in tests/training
        assert callable(getattr(importlib.import_module(module), func)), name
        assert help_text


def test_cli_help_lists_commands():
    out = subprocess.run(
        [sys.executable, "-m", "ecoshift.cli", "--help"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    for name in COMMANDS:
        assert f"  {name} " in out


def test_unknown_command_is_an_error():
    r = subprocess.run(
        [sys.executable, "-m", "ecoshift.cli", "fly"], capture_output=True, text=True
    )
    assert r.returncode == 2 and "unknown command 'fly'" in r.stderr


def test_every_repository_path_the_docs_name_exists():
    """A path in backticks (`dir/file.ext`) in the README or docs/ must exist in the checkout."""
    pattern = re.compile(r"`((?:[\w.-]+/)+[\w.-]+\.(?:md|py|csv|onnx|dbc|json|txt|png))`")
    missing = []
    # docs/design/ holds copied research notes that name files of other projects' repositories
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for m in pattern.finditer(doc.read_text()):
            rel = m.group(1)
            if rel.startswith(("runs/", "DIR/")):
                continue  # made by a command the doc tells you to run
            inside = (ROOT / rel).resolve().is_relative_to(ROOT.resolve())
            if not inside or not (ROOT / rel).exists():  # outside the checkout = missing in CI
                missing.append(f"{doc.relative_to(ROOT)}: {rel}")
    assert not missing, missing


def test_the_suite_schedule_names_existing_files():
    """tests/conftest.py's HEAVY_FIRST orders the two xdist workers' files; a renamed file would
    silently drop out of it and end up last again."""
    root = Path(__file__).resolve().parent
    spec = importlib.util.spec_from_file_location("suite_conftest", root / "conftest.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    HEAVY_FIRST = module.HEAVY_FIRST
    missing = [name for name in HEAVY_FIRST if not (root / name).is_file()]
    assert not missing
    assert len(set(HEAVY_FIRST)) == len(HEAVY_FIRST)
