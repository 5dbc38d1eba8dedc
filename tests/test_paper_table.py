"""bench/incontext/paper_table.py: the expanded table reads displacement.py's result files, a later file's cell
replaces an earlier one's, and swapped-demo, destination and other-distance points stay out."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.incontext import paper_table


@pytest.fixture(scope="module")
def table():
    return paper_table


def point(method: str, distance: float, wins: list[bool], moved: str = "target", prompt: str = "task a") -> dict:
    episodes = [{"episode": i, "success": w} for i, w in enumerate(wins)]
    return {"moved": moved, "distance_cm": distance, "method": method, "trials": len(wins),
            "rows": [{"prompt": prompt, "episodes": episodes}]}


def write(path: Path, points: list[dict]) -> Path:
    path.write_text(json.dumps({"points": points}))
    return path


def test_cells_take_the_last_file_and_leave_out_other_points(table, tmp_path):
    first = write(tmp_path / "a.json", [
        point("expert", 0.0, [True, True]),
        point("model --retarget localize", 10.0, [False, False]),
        point("model --retarget localize+swapped demo", 10.0, [True, True]),  # a control, not the model's cell
        point("prior", 10.0, [True], moved="destination"),
        point("prior", 5.0, [True]),
    ])
    second = write(tmp_path / "b.json", [point("model --retarget localize", 10.0, [True, False, True])])
    cells = table.cells([first, second])
    assert cells == {("task a", 0.0, "expert"): (2, 2), ("task a", 10.0, "model"): (2, 3)}


def test_the_table_prints_a_row_per_task_and_the_mean_of_task_rates(table, tmp_path, capsys):
    results = write(tmp_path / "r.json", [
        point("prior", 0.0, [True, False], prompt="task a"),
        point("prior", 0.0, [True, True, True, True], prompt="task b"),
    ])
    table.main([str(results)])
    out = capsys.readouterr().out
    assert "| task a | - | 1/2 |" in out and "| task b | - | 4/4 |" in out
    assert "75.0% (2 tasks)" in out  # (50% + 100%) / 2, not 5/6 pooled
