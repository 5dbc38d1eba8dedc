"""The paper's expanded table (its eight unseen tasks) from displacement.py's results: per task, success of the
scripted expert, the prior alone and the served model with nothing moved and with the task's object moved 10 cm.

    python -m bench.incontext.paper_table docs/displacement/displacement.json \\
        docs/displacement/paper_tasks/displacement.json

Each result file is one displacement.py --out folder's displacement.json; a (task, distance, method) found in
several files is taken from the last one given. Cells count trials as run (their files may differ in trials, init
states and seeds: say which in the text that cites them); a layout with no room for the move is not a trial. The model's column is the served checkpoint retargeting
(`model --retarget localize`). Prints a markdown table, one row per task, then the averages over the tasks.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bench.incontext.plot_sessions import wilson

METHODS = {"expert": "expert", "prior": "prior", "model --retarget localize": "model"}
DISTANCES = (0.0, 10.0)


def cells(paths: list[Path]) -> dict[tuple[str, float, str], tuple[int, int]]:
    """(prompt, distance, method) -> (successes, trials), the target moved, no swapped demos."""
    out = {}
    for path in paths:
        for p in json.loads(path.read_text())["points"]:
            if p["moved"] != "target" or p["method"] not in METHODS or p["distance_cm"] not in DISTANCES:
                continue
            for r in p["rows"]:
                wins = sum(e["success"] for e in r["episodes"])
                out[r["prompt"], p["distance_cm"], METHODS[p["method"]]] = (wins, len(r["episodes"]))
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__)
    p.add_argument("results", type=Path, nargs="+", help="displacement.json files")
    args = p.parse_args(argv)
    table = cells(args.results)
    prompts = list(dict.fromkeys(k[0] for k in table))
    cols = [(d, m) for d in DISTANCES for m in METHODS.values()]
    print("| task | " + " | ".join(f"{m}, {d:g} cm" for d, m in cols) + " |")
    print("|---|" + "---|" * len(cols))
    for prompt in prompts:
        row = []
        for d, m in cols:
            w, n = table.get((prompt, d, m), (0, 0))
            row.append(f"{w}/{n}" if n else "-")
        print(f"| {prompt} | " + " | ".join(row) + " |")
    means = []
    for d, m in cols:  # the mean of per-task rates, as the paper averages its tasks
        rates = [table[k][0] / table[k][1] for k in table if k[1:] == (d, m) and table[k][1]]
        means.append(f"{100 * sum(rates) / len(rates):.1f}% ({len(rates)} tasks)" if rates else "-")
    print("| mean over tasks | " + " | ".join(means) + " |")
    w = sum(table[k][0] for k in table if k[1:] == (10.0, "model"))
    n = sum(table[k][1] for k in table if k[1:] == (10.0, "model"))
    if n:
        rate, lo, hi = wilson(w, n)
        print(f"\nmodel, 10 cm, pooled: {w}/{n} = {rate:.1f}% ({lo:.1f}-{hi:.1f})")


if __name__ == "__main__":
    main()
