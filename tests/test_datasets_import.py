"""Box import rules for contextflow.datasets: it imports protocol (and numpy, pyarrow, PyAV, h5py, Pillow) only, so
sim_clients read and write datasets without torch, and the model, server and train boxes stay out."""

from __future__ import annotations

import subprocess
import sys

import pytest

# A finder that refuses torch (and everything under it) with ImportError, as an environment without torch would.
BLOCK_TORCH = (
    "import sys\n"
    "class _NoTorch:\n"
    "    def find_spec(self, name, path=None, target=None):\n"
    "        if name == 'torch' or name.startswith('torch.'):\n"
    "            raise ImportError('torch is blocked in this test')\n"
    "sys.meta_path.insert(0, _NoTorch())\n"
)
OTHER_BOXES = "('contextflow.model', 'contextflow.server', 'contextflow.train', 'contextflow.client')"


def _run(code: str, tmp_path) -> None:
    result = subprocess.run([sys.executable, "-c", BLOCK_TORCH + code], capture_output=True, text=True, timeout=120,
                            cwd=tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr


def test_datasets_imports_without_torch_or_other_boxes(tmp_path):
    _run("import contextflow.datasets as d\n"
         "d.open_dataset, d.read_episodes, d.LeRobotWriter, d.EpisodeStore, d.DatasetError\n"
         f"assert not any(m.startswith({OTHER_BOXES}) for m in sys.modules), sorted(sys.modules)\n", tmp_path)


def test_sim_clients_dataset_paths_run_without_torch(tmp_path):
    pytest.importorskip("pyarrow")
    pytest.importorskip("av")
    # write (PNG and video), re-encode, read back through contextflow-eval's load_demos: no torch anywhere
    _run("import numpy as np\n"
         "from contextflow.protocol import Episode\n"
         "from contextflow.sim_clients import collect, evaluate\n"
         "from contextflow.datasets import LeRobotWriter, reencode_as_video\n"
         "frames = np.zeros((4, 16, 16, 3), np.uint8)\n"
         "ep = Episode({'image': frames, 'wrist_image': frames}, np.zeros((4, 8)), np.zeros((4, 7)), 'pick up the milk')\n"
         "with LeRobotWriter('png', fps=10) as w:\n"
         "    w.add_episode(ep)\n"
         "reencode_as_video('png', 'video', progress=False)\n"
         "for root in ('png', 'video'):\n"
         "    (demo,) = evaluate.load_demos(root)['pick up the milk']\n"
         "    assert demo.images['image'].shape == (4, 16, 16, 3)\n"
         "assert 'torch' not in sys.modules\n"
         "assert not any(m.startswith(('contextflow.model', 'contextflow.server', 'contextflow.train'))"
         " for m in sys.modules), sorted(sys.modules)\n", tmp_path)
