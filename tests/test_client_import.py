"""The thin client never needs torch (nor the server or model boxes)."""

from __future__ import annotations

import subprocess
import sys


def test_client_imports_without_torch():
    code = (
        "import sys; sys.modules['torch'] = None\n"  # any `import torch` now fails
        "import contextflow.client as c\n"
        "boxes = ('contextflow.server', 'contextflow.model')\n"
        "assert not any(m.startswith(boxes) for m in sys.modules), sorted(sys.modules)\n"
        "c.ContextFlowClient, c.AsyncContextFlowClient, c.ChunkExecutor\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
