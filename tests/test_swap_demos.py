"""bench/incontext/swap_demos.py: each held-out task's file holds the other task's demonstration under its own
prompt, and contextflow-eval's demo loader matches it to the task it is evaluated on."""

from __future__ import annotations

import numpy as np
import pytest

from bench.incontext import swap_demos
from contextflow.protocol import Episode
from contextflow.sim_clients.evaluate import load_demos


@pytest.fixture(scope="module")
def swap():
    return swap_demos


def episode(prompt: str, steps: int, value: int) -> Episode:
    images = {"image": np.full((steps, 8, 8, 3), value, np.uint8)}
    return Episode(images, np.full((steps, 8), value, np.float32), np.full((steps, 7), value, np.float32), prompt)


def test_each_task_gets_the_other_demo_under_its_own_prompt(swap, tmp_path):
    a, b = swap.PAIRS["libero_object"]
    src = tmp_path / "demos"
    src.mkdir()
    episode(a, 5, 1).save(src / "a.npz")
    episode(b, 7, 2).save(src / "b.npz")
    episode("pick up the ketchup and place it in the basket", 3, 3).save(src / "seen.npz")
    swap.swap_suite(src, tmp_path / "out", (a, b))
    got = load_demos(tmp_path / "out")
    assert len(got) == 2  # the pair only, not the seen task
    for task, other_steps, other_value in ((a, 7, 2), (b, 5, 1)):
        (demo,) = [got[k][0] for k in got if got[k][0].prompt == task]
        assert demo.num_steps == other_steps and demo.images["image"][0, 0, 0, 0] == other_value


def test_a_missing_task_is_named(swap, tmp_path):
    a, b = swap.PAIRS["libero_object"]
    src = tmp_path / "demos"
    src.mkdir()
    episode(a, 5, 1).save(src / "a.npz")
    with pytest.raises(SystemExit, match="tomato sauce"):
        swap.swap_suite(src, tmp_path / "out", (a, b))
