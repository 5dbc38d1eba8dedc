"""One source for each figure: docs/results.json equals what scripts/results.py build computes from the committed
result files, docs/RESULTS.md's standing table is its rendering, and every percentage, N/M count and interval that
README.md, the standing table, docs/ROBOT.md and recipes/checkpoints.toml's `figures` quote is a figure of it.
docs/history/ is exempt: it keeps the figures of its day."""
from __future__ import annotations

import copy
import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def results():
    spec = importlib.util.spec_from_file_location("results_script", ROOT / "scripts" / "results.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def data():
    return json.loads((ROOT / "docs" / "results.json").read_text())


def test_results_json_is_what_build_computes(results, data):
    assert results.dumps(results.build(data)) == (ROOT / "docs" / "results.json").read_text(), (
        "docs/results.json differs from its sources: run `python scripts/results.py build && "
        "python scripts/results.py render`")


def test_a_changed_source_figure_is_caught(results, data):
    changed = copy.deepcopy(data)
    entry = next(e for e in changed["entries"] if e["id"] == "aloha_uncap")
    entry["figure"]["successes"] += 1
    assert results.dumps(results.build(changed)) != results.dumps(changed)


def test_every_entry_names_where_it_came_from(data):
    for e in data["entries"]:
        assert e["kind"] in ("standing", "tuning"), e["id"]
        assert e["command"] and e["commit"], e["id"]
        if e["source"]["reader"] == "hand":
            assert e["source"]["doc"] and e["source"]["commit"], e["id"]
        else:
            for f in e["source"]["files"]:
                assert (ROOT / f).is_file(), f"{e['id']}: {f} is not committed"
        if e["kind"] == "standing" and e["split"]["name"] == "sealed":
            assert (ROOT / e["split"]["file"]).is_file(), e["id"]


def test_standing_table_is_rendered_from_results_json(results, data):
    text = (ROOT / "docs" / "RESULTS.md").read_text()
    assert results.render(text, data) == text, "run `python scripts/results.py render`"


def test_quoted_figures_agree_with_results_json(results, data):
    assert results.check_all(data) == []


def test_every_readme_figure_stands_in_the_table(results, data):
    """README's figures are headline figures of entries the standing table shows, not parts or intervals."""
    standing = [e for e in data["entries"] if e["kind"] == "standing"]
    readme = (ROOT / "README.md").read_text()
    assert results.quoted(readme), "README quotes no figure: the checker reads nothing"
    assert results.check_text(readme, standing) == []


def test_every_changed_readme_figure_is_caught(results, data):
    """Each figure README quotes, one at a time made one off (a count's successes, a percentage's tenth), is
    flagged: README's figures stay checked as its text changes."""
    readme = (ROOT / "README.md").read_text()
    figures = [(kind, value) for kind, value, _ in results.quoted(readme) if kind in ("count", "percent")]
    assert len(figures) >= 4
    for kind, value in figures:
        if kind == "count":
            s, n = value.split("/")
            changes = [f"{int(s) + d}/{n}" for d in (-1, -2, -3, 1) if 0 <= int(s) + d <= int(n)]
            old = value
        else:
            changes = [f"{float(value) + d:.1f}%" for d in (-1.3, -2.1, -3.7, 0.7)]
            old = f"{value}%"
        # a changed figure that happens to be another entry's is not wrong as a figure: take one that is none
        new = next(c for c in changes if results.check_text(f"x {c}", data["entries"]))
        bad = results.check_text(readme.replace(old, new), data["entries"])
        assert any(new.rstrip("%") in line for line in bad), (old, new, bad)


def test_a_changed_robot_or_recipe_figure_is_caught(results, data):
    robot = (ROOT / "docs" / "ROBOT.md").read_text().replace("**58/77 = 75.3%**", "**59/77 = 76.6%**")
    assert len(results.check_text(robot, data["entries"], with_parts=True)) == 2
    figures = results.recipe_figures((ROOT / "recipes" / "checkpoints.toml").read_text())["default"]
    own = [e for e in data["entries"] if e.get("recipe") == "default"]
    assert results.check_text(figures, own) == []
    assert results.check_text(figures.replace("72/80", "73/80"), own)
    assert results.check_text(figures.replace("(81.5-94.8%)", "(80.5-94.8%)"), own)


def test_history_is_exempt_but_read_the_same_way(results, data):
    """The history files quote old figures (the first localizer's 95.0%); the checker would flag them."""
    history = (ROOT / "docs" / "history" / "2026-12-23-objects-moved.md").read_text()
    assert results.check_text(history, data["entries"])
