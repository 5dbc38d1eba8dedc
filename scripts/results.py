"""The standing figures, one source: docs/results.json, recomputed from the committed per-run result files.

    python scripts/results.py build     # recompute every entry's figure from its source files -> docs/results.json
    python scripts/results.py render    # rewrite docs/RESULTS.md's generated tables from docs/results.json
    python scripts/results.py check     # README, RESULTS, ROBOT.md and the recipes' figures against docs/results.json

docs/results.json holds one entry per benchmark. What a person writes in an entry: its `id`, what it measures,
`kind` (`standing`: measured where nothing was chosen; `tuning`: a split levers were chosen on), its split, seed and
trials, the commit that measured it, the command, and `source`: the reader and the committed files it is computed
from, with what to select in them. What `build` writes: `figure` (successes, trials, percent), the 95% Wilson
`interval` and the `parts` (per task, per suite). An entry typed by hand long ago, with no committed result file,
has `source.reader` "hand" and names the doc and commit it came from; `build` keeps its figure as typed.

After a re-measurement writes new result files: `python scripts/results.py build && python scripts/results.py
render`, then update the entry's `commit`. tests/test_results_consistency.py fails while any of this disagrees.
"""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS_JSON = ROOT / "docs" / "results.json"
RESULTS_MD = ROOT / "docs" / "RESULTS.md"
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
COMPUTED = ("figure", "interval", "parts")


# --- readers: committed result files -> successes, trials, parts -------------------------------------------------

def _load(path: str):
    return json.loads((ROOT / path).read_text())


def read_displacement(files: list[str], select: dict) -> tuple[int, int, dict]:
    """bench.incontext.displacement's displacement.json: points[] of (moved, distance_cm, method), rows per task
    with episodes[].success. Parts: per task (its prompt) and per suite."""
    parts: dict[str, list[int]] = {}
    found = 0
    for path in files:
        for point in _load(path)["points"]:
            if all(point.get(k) == v for k, v in select.items()):
                found += 1
                for row in point["rows"]:
                    s = sum(bool(e["success"]) for e in row["episodes"])
                    n = len(row["episodes"])
                    for key in (row["prompt"], row["suite"]):
                        got = parts.setdefault(key, [0, 0])
                        got[0] += s
                        got[1] += n
    if found != 1:
        raise ValueError(f"{files}: {found} points match {select} (want exactly 1)")
    suites = [v for k, v in parts.items() if k.startswith("libero_")]
    return sum(v[0] for v in suites), sum(v[1] for v in suites), parts


def read_eval(files: list[str], select: dict) -> tuple[int, int, dict]:
    """contextflow-eval's results.json: tasks[] with id, successes, trials (and episodes[].arm, demo_arm on ALOHA).
    select: `id_prefix` keeps the tasks whose id starts with it; `count` "demo_arm" counts the episodes that used
    the demo's arm instead of the successes."""
    parts: dict[str, list[int]] = {}
    prefix = select.get("id_prefix", "")
    for path in files:
        run = _load(path)
        for task in run["tasks"]:
            key = str(task["id"]) if "/" in str(task["id"]) else f"{run['suite']}/{task['id']}"
            if not key.startswith(prefix):
                continue
            if select.get("count") == "demo_arm":
                s = sum(e.get("arm") == task["demo_arm"] for e in task["episodes"])
            else:
                s = int(task["successes"])
            got = parts.setdefault(key, [0, 0])
            got[0] += s
            got[1] += int(task["trials"])
    if not parts:
        raise ValueError(f"{files}: no task matches {select}")
    s, n = sum(v[0] for v in parts.values()), sum(v[1] for v in parts.values())
    for suite in sorted({k.split("/")[0] for k in parts if "/" in k}):
        members = [v for k, v in parts.items() if k.startswith(suite + "/")]
        parts[suite] = [sum(v[0] for v in members), sum(v[1] for v in members)]
    return s, n, parts


PROXY_CELL = re.compile(r"^(\d+)/(\d+) \([\d.]+\):((?: \d+ \([\d.]+\))+)$")


def read_proxy_md(files: list[str], select: dict) -> tuple[int, int, dict]:
    """bench.incontext.localize_proxy's markdown tables (`| distance | calibration off | VARIANT ... |`, a cell
    'FOUND/TRIALS (median cm): per-task found (median) ...'), summed over every table of the files. select: `row`
    (the calibration-off cell), `column` (the variant), and `task_trials` when per-task parts are wanted."""
    s = n = tables = 0
    per_task: list[int] = []
    for path in files:
        header: list[str] | None = None
        for line in (ROOT / path).read_text().splitlines():
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if line.startswith("| distance"):
                header = cells
                continue
            if header is None or not line.startswith("|") or cells[0].startswith("---"):
                continue
            if cells[1] != select["row"]:
                continue
            m = PROXY_CELL.match(cells[header.index(select["column"])])
            if not m:
                raise ValueError(f"{path}: cannot read {cells}")
            s, n, tables = s + int(m.group(1)), n + int(m.group(2)), tables + 1
            found = [int(x) for x in re.findall(r" (\d+) \(", m.group(3))]
            per_task = [a + b for a, b in zip(per_task, found)] if per_task else found
    if not tables:
        raise ValueError(f"{files}: no row {select['row']!r}")
    parts: dict[str, list[int]] = {}
    if "task_trials" in select:
        names = select["tasks"]
        for name, found, trials in zip(names, per_task, select["task_trials"]):
            parts[name] = [found, trials * tables]
        for suite in sorted({k.split(":")[0] for k in names}):
            members = [parts[k] for k in names if k.startswith(suite + ":")]
            parts[suite] = [sum(v[0] for v in members), sum(v[1] for v in members)]
    return s, n, parts


READERS = {"displacement": read_displacement, "eval": read_eval, "proxy_md": read_proxy_md}


# --- build ---------------------------------------------------------------------------------------------------------

def wilson(s: int, n: int, z: float = 1.96) -> list[float]:
    if n == 0:
        return [0.0, 0.0]
    p = s / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [max(0.0, round(100 * (centre - half), 1)), min(100.0, round(100 * (centre + half), 1))]


def figure(s: int, n: int) -> dict:
    return {"successes": s, "trials": n, "percent": round(100 * s / n, 1) if n else None}


def compute(entry: dict) -> dict:
    """The entry with its figure, interval and parts recomputed from its source files (a hand entry: as typed)."""
    entry = dict(entry)
    source = entry["source"]
    if source["reader"] == "hand":
        f = entry["figure"]
        if "successes" in f:
            entry["figure"] = figure(f["successes"], f["trials"])
            entry["interval"] = wilson(f["successes"], f["trials"])
        return entry
    s, n, parts = READERS[source["reader"]](source["files"], source.get("select", {}))
    entry["figure"] = figure(s, n)
    entry["interval"] = wilson(s, n)
    entry["parts"] = {k: v for k, v in parts.items()}
    return entry


def build(data: dict) -> dict:
    out = dict(data)
    out["served"] = [dict(s, sampling=json.loads((ROOT / s["checkpoint"] / "sampling.json").read_text()))
                     for s in data["served"]]
    out["entries"] = [compute(e) for e in data["entries"]]
    ids = [e["id"] for e in out["entries"]]
    if len(ids) != len(set(ids)):
        raise ValueError(f"duplicate ids in {RESULTS_JSON}")
    return out


def dumps(data: dict) -> str:
    return json.dumps(data, indent=1, ensure_ascii=False) + "\n"


# --- render --------------------------------------------------------------------------------------------------------

def _fmt_figure(e: dict) -> str:
    f = e["figure"]
    if "successes" in f:
        return f"{f['successes']}/{f['trials']} = {f['percent']:.1f}%"
    return f"{f['value']} {f['unit']}"


def _split(e: dict) -> str:
    split = e["split"]
    where = f"sealed (`{split['file']}`)" if split["name"] == "sealed" else split["name"]
    return f"{where}, {e['trials_range']}, seed {e['seed']}" if e.get("seed") is not None else where


def _source(e: dict) -> str:
    source = e["source"]
    if source["reader"] == "hand":
        return f"hand: {source['doc']} at {source['commit']}"
    return ", ".join(f"`{f}`" for f in source["files"])


def render_block(data: dict) -> str:
    lines = [BEGIN, "", "| served | recipe (`recipes/checkpoints.toml`) | `sampling.json` |", "|---|---|---|"]
    for s in data["served"]:
        knobs = ", ".join(f"{k} {json.dumps(v)}" for k, v in s["sampling"].items())
        lines.append(f"| `{s['checkpoint']}` | `{s['recipe']}` | {knobs} |")
    for kind, title in (("standing", "Standing figures (nothing was chosen where they were measured):"),
                        ("tuning", "Tuning figures (measured where levers were chosen; for comparison and the recipes):")):
        lines += ["", title, "", "| id | what | figure | 95% | split, trials, seed | computed from | rebuilt by |",
                  "|---|---|---|---|---|---|---|"]
        for e in (e for e in data["entries"] if e["kind"] == kind):
            interval = f"{e['interval'][0]}-{e['interval'][1]}%" if e.get("interval") else ""
            lines.append(f"| `{e['id']}` | {e['what']} | **{_fmt_figure(e)}** | {interval} | {_split(e)} | "
                         f"{_source(e)} | `{e['command']}` |")
    lines += ["", "<!-- generated by scripts/results.py render from docs/results.json: edit those, not this -->", END]
    return "\n".join(lines)


def render(text: str, data: dict) -> str:
    start, stop = text.index(BEGIN), text.index(END) + len(END)
    return text[:start] + render_block(data) + text[stop:]


# --- check: figures quoted in prose against the entries --------------------------------------------------------

RANGE = re.compile(r"(?<![\w.])(\d+(?:\.\d+)?)-(\d+(?:\.\d+)?)%")
PERCENT = re.compile(r"(?<![\w.\-])(\d+(?:\.\d+)?)\s?%")
COUNT = re.compile(r"(?<![\w./])(\d+)/(\d+)(?![\w/])")


def quoted(text: str) -> list[tuple[str, str, int]]:
    """Every figure a text quotes: ('count', 'N/M'), ('percent', '97.5'), ('range', '81.5-94.8'), with its line."""
    found = []
    for number, line in enumerate(text.splitlines(), 1):
        for m in RANGE.finditer(line):
            found.append(("range", f"{m.group(1)}-{m.group(2)}", number))
        for m in PERCENT.finditer(RANGE.sub("", line)):
            found.append(("percent", m.group(1), number))
        for m in COUNT.finditer(line):
            found.append(("count", f"{m.group(1)}/{m.group(2)}", number))
    return found


def _figures(entries: list[dict], with_parts: bool) -> tuple[set, set, set]:
    counts, percents, ranges = set(), set(), set()
    for e in entries:
        f = e["figure"]
        if "successes" not in f:
            continue
        pairs = [(f["successes"], f["trials"])]
        if with_parts:
            pairs += [tuple(v) for v in e.get("parts", {}).values()]
        for s, n in pairs:
            counts.add(f"{s}/{n}")
            percents.add(100 * s / n)
        if e.get("interval"):
            ranges.add(tuple(e["interval"]))
    return counts, percents, ranges


def check_text(text: str, entries: list[dict], with_parts: bool = False) -> list[str]:
    """The figures of `text` that no entry has: an N/M count that is no entry's successes/trials, a percentage that
    no entry's percent rounds to at the quoted precision, an interval that is no entry's. With parts, per-task and
    per-suite counts of an entry count too (ROBOT.md's breakdowns)."""
    counts, percents, ranges = _figures(entries, with_parts)
    bad = []
    for kind, value, line in quoted(text):
        if kind == "count":
            ok = value in counts
        elif kind == "percent":
            places = len(value.split(".")[1]) if "." in value else 0
            ok = any(abs(p - float(value)) <= 0.5 * 10 ** -places + 1e-9 for p in percents)  # as rounded
        else:
            lo, hi = (float(x) for x in value.split("-"))
            ok = any(abs(lo - a) < 0.051 and abs(hi - b) < 0.051 for a, b in ranges)
        if not ok:
            bad.append(f"line {line}: {value}{'%' if kind != 'count' else ''} is no figure of docs/results.json")
    return bad


def recipe_figures(toml_text: str) -> dict[str, str]:
    """recipes/checkpoints.toml's `figures` strings by checkpoint or ablation name."""
    recipes = tomllib.loads(toml_text)
    out = {}
    for table in ("checkpoints", "ablations"):
        for name, body in recipes.get(table, {}).items():
            if "figures" in body:
                out[name] = body["figures"]
    return out


def check_all(data: dict) -> list[str]:
    entries = data["entries"]
    bad = [f"README.md {b}" for b in check_text((ROOT / "README.md").read_text(), entries)]
    bad += [f"docs/ROBOT.md {b}" for b in check_text((ROOT / "docs/ROBOT.md").read_text(), entries, with_parts=True)]
    text = RESULTS_MD.read_text()
    if render(text, data) != text:
        bad.append("docs/RESULTS.md: the standing table is not what `scripts/results.py render` writes")
    table = text[text.index(BEGIN):text.index(END)]
    bad += [f"docs/RESULTS.md standing table {b}" for b in check_text(table, entries)]
    for name, figures in recipe_figures((ROOT / "recipes/checkpoints.toml").read_text()).items():
        own = [e for e in entries if e.get("recipe") == name]
        if not own:
            bad.append(f"recipes/checkpoints.toml {name}: figures {figures!r} but no entry has recipe {name!r}")
        bad += [f"recipes/checkpoints.toml {name}: {b}" for b in check_text(figures, own)]
    return bad


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("command", choices=("build", "render", "check"))
    args = p.parse_args(argv)
    data = json.loads(RESULTS_JSON.read_text())
    if args.command == "build":
        RESULTS_JSON.write_text(dumps(build(data)))
        print(f"wrote {RESULTS_JSON.relative_to(ROOT)}: {len(data['entries'])} entries")
    elif args.command == "render":
        RESULTS_MD.write_text(render(RESULTS_MD.read_text(), data))
        print(f"rendered {RESULTS_MD.relative_to(ROOT)} from {RESULTS_JSON.relative_to(ROOT)}")
    else:
        bad = check_all(data)
        print("\n".join(bad) or "every quoted figure is in docs/results.json")
        return 1 if bad else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
