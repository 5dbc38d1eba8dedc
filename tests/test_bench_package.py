"""bench/ is a package (`python -m bench.NAME` from the repository root): every module imports without doing work,
none edits sys.path, and none starts contextflow-serve itself (server/launch.py is the one launcher)."""

from __future__ import annotations

import ast
import importlib
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # before a bench module's imports reach mujoco

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"
MODULES = sorted(".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
                 for p in BENCH.rglob("*.py"))
SERVER_CLI = "contextflow.server.cli"
SERVE_COMMAND = re.compile(r"(^|/)contextflow-serve$")  # the entry point as an argv word (help texts only name it)
SHELL_SERVE = re.compile(r"(^|[\s/;&|(\"'])contextflow-serve($|[\s\"'])|contextflow\.server\.cli")


def python_files() -> list[Path]:
    return sorted(BENCH.rglob("*.py"))


def docstrings(tree: ast.AST) -> set[int]:
    """ids of the string constants that are a module's, class's or function's docstring (prose, not code)."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                out.add(id(first.value))
    return out


def offences(path: Path, root: Path = ROOT) -> list[str]:
    """Where a bench file edits sys.path or names the server's command as something to run."""
    tree = ast.parse(path.read_text(), str(path))
    prose = docstrings(tree)
    found = []
    for node in ast.walk(tree):
        where = f"{path.relative_to(root)}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.Attribute) and node.attr == "path" and isinstance(node.value, ast.Name) \
                and node.value.id == "sys":
            found.append(f"{where}: sys.path")
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in prose \
                and (SERVER_CLI in node.value or SERVE_COMMAND.search(node.value.strip())):
            found.append(f"{where}: starts the server itself ({node.value.strip()[:60]!r}): use "
                         "contextflow.server.launch")
    return found


def shell_offences(script: Path, root: Path = ROOT) -> list[str]:
    """Where a bench shell script starts the server itself (outside comments)."""
    found = []
    for n, line in enumerate(script.read_text().splitlines(), 1):
        code = "" if line.lstrip().startswith("#") else line.split(" #", 1)[0]
        if SHELL_SERVE.search(code):
            found.append(f"{script.relative_to(root)}:{n}: starts the server itself: use "
                         "python -m contextflow.server.launch")
    return found


def test_every_bench_module_is_in_the_package():
    assert "bench" in MODULES and "bench.incontext" in MODULES
    assert (BENCH / "__init__.py").is_file() and (BENCH / "incontext" / "__init__.py").is_file()


def test_no_bench_file_edits_sys_path_or_starts_the_server_itself():
    found = [o for path in python_files() for o in offences(path)]
    found += [o for script in sorted(BENCH.rglob("*.sh")) for o in shell_offences(script)]
    assert not found, "\n".join(found)


def test_the_checks_catch_what_they_look_for(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text('"""Runs `python -m contextflow.server.cli` (prose is fine)."""\nimport subprocess, sys\n'
                   'sys.path.insert(0, ".")\n'
                   'subprocess.Popen([sys.executable, "-m", "contextflow.server.cli", "--port", "0"])\n'
                   'subprocess.Popen([".venv/bin/contextflow-serve"])\n'
                   'HELP = "extra contextflow-serve flags"\n')
    found = offences(bad, tmp_path)
    assert [f.split(":")[1] for f in found] == ["3", "4", "5"], found
    sh = tmp_path / "bad.sh"
    sh.write_text('#!/usr/bin/env bash\n# contextflow-serve in a comment is fine\n'
                  '"$BIN/contextflow-serve" --ckpt x > log &  # started by hand\n'
                  'python -m contextflow.server.cli --port 8000 &\n'
                  'read -r PID URL < <(python -m contextflow.server.launch --log log -- --torch-threads 1)\n')
    assert [f.split(":")[1] for f in shell_offences(sh, tmp_path)] == ["3", "4"]


@pytest.mark.parametrize("name", MODULES)
def test_bench_module_imports_without_doing_work(name, capfd):
    try:
        importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.split(".")[0] in ("bench", "contextflow", "deploy"):
            raise
        pytest.skip(f"{name} needs {exc.name}, not installed here")
    out, _ = capfd.readouterr()
    assert out == "", f"importing {name} printed (work at import time?):\n{out[:500]}"


def test_a_bench_runs_as_a_module_from_the_repository_root():
    done = subprocess.run([sys.executable, "-m", "bench.incontext.paper_table", "--help"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "displacement.json" in done.stdout
