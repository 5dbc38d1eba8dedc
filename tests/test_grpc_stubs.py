"""The committed gRPC stubs are what protocol/contextflow.proto gives with the regeneration command it names."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("grpc_tools")

ROOT = Path(__file__).resolve().parents[1]
STUBS = ("contextflow_pb2.py", "contextflow_pb2_grpc.py")


def regeneration_command(out: Path) -> list[str]:
    """The protoc call of the comment at the top of contextflow.proto, into `out`."""
    text = (ROOT / "protocol" / "contextflow.proto").read_text()
    assert "-Icontextflow/protocol=protocol" in text and "--grpc_python_out=build/grpc_stubs" in text
    return [sys.executable, "-m", "grpc_tools.protoc", "-Icontextflow/protocol=protocol", f"--python_out={out}",
            f"--grpc_python_out={out}", "protocol/contextflow.proto"]


def test_regenerating_the_stubs_gives_the_committed_files(tmp_path):
    subprocess.run(regeneration_command(tmp_path), cwd=ROOT, check=True, timeout=120)
    for name in STUBS:
        fresh = (tmp_path / "contextflow" / "protocol" / name).read_text()
        committed = (ROOT / "protocol" / name).read_text()
        assert fresh == committed, f"protocol/{name} is stale: regenerate it (see protocol/contextflow.proto)"


def test_the_grpc_stub_imports_the_package_module():
    text = (ROOT / "protocol" / "contextflow_pb2_grpc.py").read_text()
    assert re.search(r"^from contextflow\.protocol import contextflow_pb2 ", text, re.M)
