"""The robot-side distribution (client_dist/: contextflow-client = protocol/ + client/): Python 3.8 is enough for
it, its wheel holds those two folders and nothing else, and that wheel alone, in a clean venv without torch,
talks to a real server (with the installed websockets and with 13.1, the last release for Python 3.8)."""

from __future__ import annotations

import ast
import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
from conftest import ServerProcess, expected_actions, make_episode, make_obs

ROOT = Path(__file__).resolve().parents[1]
ROBOT_FOLDERS = {"protocol": "contextflow/protocol", "client": "contextflow/client"}  # folder -> path in the wheel
FLOOR = "3.8"
WS_FOR_PY38 = "13.1"  # websockets 14 dropped Python 3.8


# ---------------------------------------------------------------- the Python floor


def vermin_report(paths: list[Path]) -> tuple[int, str]:
    """vermin's verdict on `paths` for Python FLOOR: exit code 0 unless something needs a newer Python."""
    result = subprocess.run(
        [sys.executable, "-c", "import sys, vermin; sys.exit(vermin.main())",  # vermin has no __main__
         f"-t={FLOOR}-", "--no-tips", "--violations", *map(str, paths)],
        capture_output=True, text=True, timeout=120,
    )
    return result.returncode, result.stdout + result.stderr


_BUILTIN_TYPES = {"int", "float", "complex", "str", "bytes", "bool", "dict", "list", "tuple", "set", "frozenset",
                  "type", "object"}
_GENERIC_BUILTINS = {"dict", "list", "tuple", "set", "frozenset", "type"}
_NEWER_METHODS = {"removeprefix": "3.9", "removesuffix": "3.9", "bit_count": "3.10"}


def _type_like(node: ast.AST) -> bool:
    if isinstance(node, ast.Constant):
        return node.value is None
    name = node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute) else ""
    # a class-like name (Episode, np.ndarray is caught by its `| None`); ALL_CAPS names are bit-flag constants
    return name in _BUILTIN_TYPES or (name[:1].isupper() and not (len(name) > 1 and name.isupper()))


def runtime_newer_python(path: Path) -> list[str]:
    """What vermin cannot see, since it does not know a name's type: `X | Y` of types and `list[int]` evaluated at
    run time (3.10 / 3.9), str methods newer than 3.8, and annotations without `from __future__ import
    annotations` (which is what lets `int | None` and `dict[str, Any]` stand in annotations on 3.8)."""
    tree = ast.parse(path.read_text(), str(path))
    annotations: set[int] = set()
    has_future = any(isinstance(n, ast.ImportFrom) and n.module == "__future__"
                     and any(a.name == "annotations" for a in n.names) for n in tree.body)
    found = []
    for node in ast.walk(tree):
        ann = []
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            args = node.args
            ann = [a.annotation for a in [*args.posonlyargs, *args.args, *args.kwonlyargs, args.vararg, args.kwarg]
                   if a is not None and a.annotation is not None] + ([node.returns] if node.returns else [])
        elif isinstance(node, ast.AnnAssign):
            ann = [node.annotation]
        for a in ann:
            annotations.update(id(sub) for sub in ast.walk(a))
        if ann and not has_future:
            found.append(f"{path}:{node.lineno}: annotations need `from __future__ import annotations` on 3.8")
            has_future = True  # once per file
    for node in ast.walk(tree):
        if id(node) in annotations:
            continue
        where = f"{path}:{getattr(node, 'lineno', 0)}"
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.BitOr) and (
                _type_like(node.left) or _type_like(node.right)):
            found.append(f"{where}: `X | Y` of types evaluated at run time needs 3.10 (use typing.Union/Optional)")
        elif isinstance(node, ast.Subscript) and isinstance(node.value, ast.Name) and node.value.id in _GENERIC_BUILTINS:
            found.append(f"{where}: `{node.value.id}[...]` evaluated at run time needs 3.9 (use typing.{node.value.id.title()})")
        elif isinstance(node, ast.Attribute) and node.attr in _NEWER_METHODS:
            found.append(f"{where}: `.{node.attr}` needs {_NEWER_METHODS[node.attr]}")
    return found


def robot_sources() -> list[Path]:
    return sorted(p for folder in ROBOT_FOLDERS for p in (ROOT / folder).rglob("*.py"))


def test_protocol_and_client_need_no_python_newer_than_3_8():
    rc, report = vermin_report([ROOT / folder for folder in ROBOT_FOLDERS])
    assert rc == 0, f"vermin: something in protocol/ or client/ needs Python > {FLOOR}:\n{report}"
    found = [line for path in robot_sources() for line in runtime_newer_python(path)]
    assert not found, "\n".join(found)


def test_the_floor_check_catches_newer_python(tmp_path):
    probe = tmp_path / "probe.py"
    for snippet in ("def f(v):\n    match v:\n        case 1:\n            return 2\n",
                    "import asyncio\nasyncio.to_thread(print)\n", "pairs = list(zip([1], [2], strict=True))\n"):
        probe.write_text(snippet)
        assert vermin_report([probe])[0] != 0, snippet
    for snippet in ("from __future__ import annotations\nclass A: pass\nclass B: pass\nR = A | B\n",
                    "from __future__ import annotations\nMaybe = int | None\n",
                    "from __future__ import annotations\nRows = list[int]\n",
                    "def f(s):\n    return s.removeprefix('a')\n",
                    "def f(x: int) -> int:\n    return x\n"):
        probe.write_text(snippet)
        assert runtime_newer_python(probe), snippet
    probe.write_text("from __future__ import annotations\ndef f(x: int | None, m: dict[str, list[int]]) -> A | B:\n"
                     "    flags = READ | WRITE\n    return mask_a | mask_b\n")
    assert not runtime_newer_python(probe)


# ---------------------------------------------------------------- the distribution


def _pyproject(path: Path) -> dict:
    return tomllib.loads(path.read_text())["project"]


def test_client_distribution_matches_the_full_one():
    """One version and one dependency list for the same code, and names that are ours on PyPI."""
    full, robot = _pyproject(ROOT / "pyproject.toml"), _pyproject(ROOT / "client_dist" / "pyproject.toml")
    assert (full["name"], robot["name"]) == ("contextflow-serving", "contextflow-client")
    assert robot["version"] == full["version"]
    assert robot["dependencies"] == full["dependencies"]
    assert robot["requires-python"] == f">={FLOOR}"


@pytest.fixture(scope="module")
def client_wheel(tmp_path_factory) -> Path:
    """`pip wheel ./client_dist` with this venv's setuptools: no index, no network."""
    out = tmp_path_factory.mktemp("wheel")
    shutil.rmtree(ROOT / "client_dist" / "build", ignore_errors=True)  # stale files there would enter the wheel
    result = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
         "-w", str(out), str(ROOT / "client_dist")],
        capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    (wheel,) = out.glob("contextflow_client-*-py3-none-any.whl")
    return wheel


def test_wheel_holds_protocol_and_client_only(client_wheel):
    with zipfile.ZipFile(client_wheel) as zf:
        names = zf.namelist()
        wheel_meta = zf.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    code = sorted(n for n in names if ".dist-info/" not in n)
    rels = [p.relative_to(ROOT).parts for p in robot_sources()]  # ("protocol", "codec.py"), ...
    want = sorted(["/".join([ROBOT_FOLDERS[parts[0]], *parts[1:]]) for parts in rels]
                  + ["contextflow/protocol/contextflow.proto"])  # the gRPC spec, beside its stubs
    assert code == want
    assert "Requires-Python: >=3.8" in wheel_meta
    requires = [line.split(": ", 1)[1] for line in wheel_meta.splitlines() if line.startswith("Requires-Dist:")]
    assert {r.split(">")[0] for r in requires if "extra ==" not in r} == {"numpy", "msgpack", "websockets"}
    assert {r.split(">")[0] for r in requires if "extra ==" in r} == {"grpcio", "protobuf"}  # [grpc] only


ROBOT_SCRIPT = r"""
import asyncio, importlib, json, sys
import numpy as np
import websockets
import contextflow.client
from contextflow.client import AsyncContextFlowClient, ContextFlowClient
from contextflow.protocol import Episode

url, demo_path, obs_path, out_path = sys.argv[1:5]
report = {"client_file": contextflow.client.__file__, "websockets": websockets.__version__}
for name in ("torch", "contextflow.server", "contextflow.model"):
    try:
        importlib.import_module(name)
        report[name] = "importable"
    except ImportError:
        report[name] = "missing"
episode = Episode.load(demo_path)
with np.load(obs_path) as f:
    obs = {"images": {k[len("images/"):]: f[k] for k in f.files if k.startswith("images/")}, "state": f["state"]}
with ContextFlowClient(url) as client:
    client.set_demo(episode)
    sync_actions = client.infer(obs, seed=7)

async def run_async():
    async with AsyncContextFlowClient(url) as client:
        await client.set_demo(episode)
        return await client.infer(obs, seed=7)

async_actions = asyncio.run(run_async())
report["shape"] = list(sync_actions.shape)
np.savez(out_path, sync=sync_actions, async_=async_actions)
print(json.dumps(report))
"""


def _run(cmd: list, timeout: float = 180, **kw) -> str:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                            env={**env, "PIP_DISABLE_PIP_VERSION_CHECK": "1"}, **kw)
    assert result.returncode == 0, f"{cmd}:\n{result.stdout}\n{result.stderr}"
    return result.stdout


@pytest.mark.slow
def test_wheel_alone_in_a_clean_venv_talks_to_a_real_server(client_wheel, tiny_ckpt, tiny_policy, meta, tmp_path):
    venv = tmp_path / "robot-venv"
    _run([sys.executable, "-m", "venv", str(venv)])  # no system site packages: nothing of this venv leaks in
    py = venv / "bin" / "python"
    pins = tmp_path / "pins.txt"  # the versions the rest of the suite runs with (fast: pip's cache has them)
    pins.write_text("".join(f"{d}=={metadata.version(d)}\n" for d in ("numpy", "msgpack", "websockets")))
    pip = [str(py), "-m", "pip", "install", "-q", "--retries", "2", "--timeout", "30"]
    _run([*pip, "-c", str(pins), str(client_wheel)])  # dependencies come from the wheel's metadata

    episode, obs = make_episode(meta, seed=5, steps=30), make_obs(meta, 5)
    demo_path, obs_path = tmp_path / "demo.npz", tmp_path / "obs.npz"
    episode.save(demo_path)
    np.savez(obs_path, state=obs["state"], **{f"images/{cam}": img for cam, img in obs["images"].items()})
    want = expected_actions(tiny_policy, meta, episode, obs, seed=7)

    server = ServerProcess(["--ckpt", str(tiny_ckpt)])
    try:
        for websockets_version in (metadata.version("websockets"), WS_FOR_PY38):
            if websockets_version == WS_FOR_PY38:
                _run([*pip, f"websockets=={WS_FOR_PY38}"])
            out_path = tmp_path / f"actions-{websockets_version}.npz"
            # -I: neither the working directory nor PYTHONPATH may supply contextflow (cwd is not the repo anyway)
            line = _run([str(py), "-I", "-c", ROBOT_SCRIPT, server.url, str(demo_path), str(obs_path), str(out_path)],
                        cwd=tmp_path, timeout=120).strip().splitlines()[-1]
            report = json.loads(line)
            assert report["websockets"] == websockets_version
            assert Path(report["client_file"]).is_relative_to(venv), report
            assert (report["torch"], report["contextflow.server"], report["contextflow.model"]) == ("missing",) * 3
            assert report["shape"] == [meta.action_horizon, meta.action_dim]
            with np.load(out_path) as got:
                np.testing.assert_allclose(got["sync"], want, atol=1e-5)
                np.testing.assert_allclose(got["async_"], want, atol=1e-5)
    finally:
        server.stop()
