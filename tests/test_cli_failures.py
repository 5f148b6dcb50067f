"""Every subcommand, given a bad argument, a missing file, an unusable policy or a missing bus,
fails the way the project promises: a non-zero exit, one line that names the problem, and no
traceback (``ecoshift --debug`` is the only way to get one).

The cases run as real ``ecoshift`` processes, several at a time, so the whole walk costs about
as much as its slowest few start-ups.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from ecoshift.cli import COMMANDS
from ecoshift.cli import main as cli_main

ROOT = Path(__file__).parents[1]
POLICY = ROOT / "policies" / "rl_a.onnx"


def _unused_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _bad_policies(d: Path) -> dict[str, Path]:
    """A truncated copy of a shipped policy (its manifest beside it) and random bytes with a
    manifest that matches them (so the ONNX parser itself has to refuse the file)."""
    import hashlib

    trunc = d / "trunc.onnx"
    trunc.write_bytes(POLICY.read_bytes()[:2000])
    shutil.copy(POLICY.with_name("rl_a.manifest.json"), d / "trunc.manifest.json")
    garbage = d / "garbage.onnx"
    data = bytes(range(256)) * 8
    garbage.write_bytes(data)
    (d / "garbage.manifest.json").write_text(
        json.dumps({"sha256": hashlib.sha256(data).hexdigest(), "size_bytes": len(data)})
    )
    return {"truncated": trunc, "garbage": garbage}


def _cases(d: Path) -> list[tuple[str, str, list[str]]]:
    """(command, what is wrong, arguments)."""
    bus = ["-i", "remote", "-c", f"ws://127.0.0.1:{_unused_port()}/"]
    bad = _bad_policies(d)
    cases: list[tuple[str, str, list[str]]] = [
        (name, "bad argument", ["--no-such-flag"]) for name in COMMANDS
    ]
    cases += [
        ("demo", "missing file", ["--cycle", "nosuch.csv"]),
        ("demo", "missing file", ["--policy", "nosuch.onnx"]),
        ("plant", "missing file", ["--cycle", "nosuch.csv", *bus]),
        ("controller", "missing file", ["--policy", "nosuch.onnx", *bus]),
        ("evaluate", "missing file", ["--cycle", "nosuch.csv"]),
        ("evaluate", "missing file", ["--controller", "nosuch.onnx"]),
        ("train", "missing file", ["--cycle", "nosuch.csv", "--out", str(d / "t")]),
        ("collect", "missing file", ["--policy", "nosuch.onnx", "--out", str(d / "c"), *bus]),
        ("collect-train", "missing file", ["--policy", "nosuch.onnx", "--out", str(d / "ct")]),
        ("export", "missing file", ["--checkpoint", "nosuch.pt", "-o", str(d / "x.onnx")]),
        ("report", "missing file", ["--out", str(d / "r"), "--policy-a", "nosuch.onnx"]),
        ("decode", "missing file", ["nosuch.log", "-o", str(d / "dec")]),
        ("plot", "missing file", ["nosuch.log", "-s", "EngSpeed", "-o", str(d / "p.png")]),
        ("dbc", "missing file", ["--dbc", "nosuch.dbc"]),
        ("hub", "bad argument", ["--port", "99999"]),
        ("demo", "missing bus", [*bus, "--policy", "baseline", "--cycle", "hudds"]),
        ("plant", "missing bus", [*bus, "--cycle", "hudds"]),
        ("controller", "missing bus", [*bus, "--policy", "baseline"]),
        ("collect", "missing bus", [*bus, "--policy", "baseline", "--out", str(d / "c2")]),
        ("collect-train", "missing bus", [*bus, "--out", str(d / "ct2")]),
        ("bus-demo", "missing bus", bus),
    ]
    for kind, path in bad.items():  # item 1 of issue 17: never scored as if it ran
        cases += [
            ("demo", f"{kind} policy", ["--policy", str(path), "--cycle", "hudds"]),
            ("evaluate", f"{kind} policy", ["--controller", str(path), "--cycle", "hudds"]),
            ("report", f"{kind} policy", ["--out", str(d / f"r_{kind}"), "--policy-b", str(path)]),
            ("controller", f"{kind} policy", ["--policy", str(path), *bus]),
            ("collect", f"{kind} policy", ["--policy", str(path), "--out", str(d / kind), *bus]),
        ]
    return cases


def _run(name: str, args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(
            [sys.executable, "-m", "ecoshift.cli", name, *args],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=cwd,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
    except subprocess.TimeoutExpired as exc:
        return subprocess.CompletedProcess(exc.cmd, -1, "", f"TIMEOUT after {exc.timeout} s")


def _message_lines(stderr: str) -> list[str]:
    """The lines that carry a message: not argparse's usage block, not indented continuation
    or hint lines, not progress-bar redraws."""
    out = []
    in_usage = False
    for line in stderr.splitlines():
        if not line.strip() or "\r" in line or "%|" in line:
            continue
        if line.startswith("usage:"):
            in_usage = True
            continue
        if line[0].isspace():
            continue  # a usage continuation or a hint under the message
        if ": warning: " in line:
            continue  # a warning beside the error (e.g. "no --key") is not a second error
        in_usage = False
        out.append(line)
    del in_usage
    return out


def test_every_command_fails_with_one_line_and_no_traceback(tmp_path):
    cases = _cases(tmp_path)
    assert {c[0] for c in cases} == set(COMMANDS)
    with ThreadPoolExecutor(max_workers=4) as pool:
        results = list(pool.map(lambda c: _run(c[0], c[2], tmp_path), cases))
    problems = []
    for (name, what, args), r in zip(cases, results):
        lines = _message_lines(r.stderr)
        why = []
        if r.returncode == 0:
            why.append("exit code 0")
        if "Traceback" in r.stderr + r.stdout or "internal error" in r.stderr:
            why.append("traceback / internal error")
        if len(lines) != 1 or not lines[0].startswith(f"ecoshift {name}"):
            why.append(f"expected one 'ecoshift {name}: ...' line, got {lines}")
        if what == "missing file" and not re.search(r"nosuch\.\w+: no such \w+ file", r.stderr):
            why.append("missing-file message is not '<path>: no such <kind> file'")
        if what.endswith("policy") and (r.returncode != 2 or "over the bus" in r.stdout):
            why.append(f"unusable policy: exit {r.returncode}, must be 2 before anything runs")
        if why:
            problems.append(f"{name} {' '.join(args)} [{what}]: {'; '.join(why)}\n{r.stderr}")
    assert not problems, "\n\n".join(problems)


@pytest.mark.parametrize("name", list(COMMANDS))
def test_help_texts_have_no_restructuredtext_markup(name, capsys):
    with pytest.raises(SystemExit) as info:
        cli_main([name, "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith("usage: ecoshift ")
    assert "``" not in text and ":class:" not in text and ":func:" not in text
    if name == "demo":
        assert "(default: ftp_hudds)" in " ".join(text.split())


def test_debug_shows_the_traceback(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "ecoshift.cli", "--debug", "dbc", "--dbc", "nosuch.dbc"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert r.returncode != 0 and "Traceback" in r.stderr and "FileNotFoundError" in r.stderr
