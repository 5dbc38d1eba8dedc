"""Tables and a plot from a bench/incontext/run.sh output folder: success per task and variant on the held-out
(unseen) and seen tasks, success against training samples (the `curve` stage), the offline action error
(offline.py), the wall time of each stage, the final loss.

    python -m bench.incontext.report runs/incontext [--md runs/incontext/report.md] [--png docs/results.png]
"""

from __future__ import annotations

import argparse
import csv
import json
import textwrap
from pathlib import Path

VARIANTS = {"contextflow": "ContextFlow", "paper_attention": "ContextFlow, paper attention",
            "plain": "ContextFlow-Plain", "mlp_l1": "MLP-L1 head", "text_only": "text-only (no demo)",
            "contextflow_long": "ContextFlow, 2x steps (outside the equal budget)",
            "bundled_1215": "previous default (2026-12-15)"}
SUITES = ("libero_object", "libero_spatial")


def _results(out: Path, variant: str, split: str) -> list[dict]:
    """Per-task rows ({task, successes, trials, suite}) of one variant and split, over both suites."""
    rows = []
    for suite in SUITES:
        path = out / "eval" / variant / f"{split}_{suite}" / "results.json"
        if path.exists():
            for r in json.loads(path.read_text())["tasks"]:
                rows.append({"suite": suite, "task": r["task"], "successes": r["successes"], "trials": r["trials"]})
    return rows


def _rate(rows: list[dict]) -> float:
    """Mean of per-task success rates (each task weighs the same)."""
    return sum(r["successes"] / r["trials"] for r in rows) / len(rows) if rows else float("nan")


def _short(task: str) -> str:
    return task.replace("pick up the ", "").replace(" and place it", "").replace("black bowl ", "bowl ")


def _final_loss(out: Path, variant: str) -> str:
    path = out / "ckpt" / variant / "loss.csv"
    if not path.exists():
        return "-"
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    tail = [float(r["loss"]) for r in rows[-10:]]
    return f"{sum(tail) / len(tail):.3f}" if tail else "-"


def split_table(out: Path, split: str) -> tuple[str, dict]:
    """Variants (rows) x tasks (columns) for one split ("unseen" or "seen"), with the mean of per-task rates."""
    table = {v: rows for v in VARIANTS if (rows := _results(out, v, split))}
    if not table:
        return f"no {split} results yet\n", table
    tasks = list(dict.fromkeys((r["suite"], r["task"]) for rows in table.values() for r in rows))
    lines = ["| variant | " + " | ".join(_short(t) for _, t in tasks) + " | **average** | final train loss* |",
             "|" + "---|" * (len(tasks) + 3)]
    for v, rows in table.items():
        by_task = {(r["suite"], r["task"]): r for r in rows}
        cells = [f"{by_task[k]['successes']}/{by_task[k]['trials']}" if k in by_task else "-" for k in tasks]
        lines.append(f"| {VARIANTS[v]} | " + " | ".join(cells) + f" | **{_rate(rows):.1%}** | {_final_loss(out, v)} |")
    return "\n".join(lines) + "\n", table


def offline_table(out: Path) -> str:
    path = out / "offline.json"
    if not path.exists():
        return "no offline.json (bench/incontext/offline.py)\n"
    res = json.loads(path.read_text())
    lines = [f"mean |predicted - expert| over the first {res['horizon']} actions of each chunk, every {res['every']} "
             "steps of other expert episodes of the held-out tasks", "",
             "| variant | with the task's demo | with the other held-out task's demo | wrong - right |",
             "|---|---|---|---|"]
    for v, r in res["variants"].items():
        lines.append(f"| {VARIANTS.get(v, v)} | {r['right_demo']:.4f} | {r['wrong_demo']:.4f} | "
                     f"{r['wrong_demo'] - r['right_demo']:+.4f} |")
    if "mean_action" in res:
        lines.append(f"| constant mean action (no policy) | {res['mean_action']:.4f} | | |")
    return "\n".join(lines) + "\n"


def curve_rows(out: Path) -> list[dict]:
    """Success of each saved step of each curve variant (run.sh's `curve` stage): held-out and seen rates."""
    rows = []
    for vdir in sorted((out / "curve").glob("*")):
        cfg_path = out / "ckpt" / vdir.name / "train_config.json"
        per_step = 0
        if cfg_path.exists():
            train = json.loads(cfg_path.read_text())["train"]
            per_step = train["batch_size"] * train.get("grad_accum", 1)
        for sdir in sorted(vdir.glob("step_*")):
            step = int(sdir.name.split("_")[1])
            row = {"variant": vdir.name, "step": step, "samples": step * per_step}
            for split in ("unseen", "seen"):
                tasks = []
                for suite in SUITES:
                    path = sdir / f"{split}_{suite}" / "results.json"
                    if path.exists():
                        tasks += json.loads(path.read_text())["tasks"]
                row[split] = (sum(t["successes"] / t["trials"] for t in tasks) / len(tasks)) if tasks else None
                row[f"{split}_trials"] = sum(t["trials"] for t in tasks)
            rows.append(row)
    return rows


def curve_table(rows: list[dict]) -> str:
    if not rows:
        return "no curve results (run.sh's `curve` stage)\n"
    fmt = lambda r, k: "-" if r[k] is None else f"{r[k]:.1%} ({r[k + '_trials']} trials)"  # noqa: E731
    lines = ["| variant | step | training samples | held-out success | seen success |", "|---|---|---|---|---|"]
    lines += [f"| {VARIANTS.get(r['variant'], r['variant'])} | {r['step']} | {r['samples']:,} | {fmt(r, 'unseen')} | "
              f"{fmt(r, 'seen')} |" for r in rows]
    return "\n".join(lines) + "\n"


def plot_curve(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for v in dict.fromkeys(r["variant"] for r in rows):
        mine = [r for r in rows if r["variant"] == v]
        for split, style in (("unseen", "-o"), ("seen", "--s")):
            pts = [(r["samples"], 100 * r[split]) for r in mine if r[split] is not None]
            if pts:
                ax.plot(*zip(*pts), style, label=f"{VARIANTS.get(v, v)}, {'held-out' if split == 'unseen' else 'seen'}")
    ax.set_xlabel("training samples (this run)")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("success against training samples")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def times_table(out: Path) -> str:
    path = out / "times.tsv"
    if not path.exists():
        return "no times.tsv\n"
    lines = ["| stage | wall time |", "|---|---|"]
    for name, seconds in (line.split("\t") for line in path.read_text().splitlines() if line.strip()):
        s = int(seconds)
        lines.append(f"| {name} | {s // 60} min {s % 60:02d} s |")
    return "\n".join(lines) + "\n"


def plot(table: dict, offline: dict | None, path: Path) -> None:
    """Left: success per held-out task and variant. Right (with offline.json): action error, right vs wrong demo."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tasks = list(dict.fromkeys((r["suite"], r["task"]) for rows in table.values() for r in rows))
    labels = [textwrap.fill(_short(t), 18) for _, t in tasks] + ["average"]
    x = np.arange(len(labels))
    width = 0.8 / len(table)
    fig, axes = plt.subplots(1, 2 if offline else 1, figsize=(15 if offline else 10, 4.4),
                             gridspec_kw={"width_ratios": [2, 1]} if offline else None, squeeze=False)
    ax = axes[0, 0]
    for k, (v, rows) in enumerate(table.items()):
        by_task = {(r["suite"], r["task"]): r["successes"] / r["trials"] for r in rows}
        ys = [by_task.get(t, 0.0) for t in tasks] + [_rate(rows)]
        ax.bar(x + (k - (len(table) - 1) / 2) * width, [100 * y for y in ys], width, label=VARIANTS[v])
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.set_title("held-out LIBERO tasks, one in-context demo each (cpu preset)")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    if offline:
        ax = axes[0, 1]
        names = list(offline["variants"])
        xs = np.arange(len(names))
        right = [offline["variants"][v]["right_demo"] for v in names]
        wrong = [offline["variants"][v]["wrong_demo"] for v in names]
        ax.bar(xs - 0.2, right, 0.4, label="the task's demo")
        ax.bar(xs + 0.2, wrong, 0.4, label="the other task's demo")
        if "mean_action" in offline:
            ax.axhline(offline["mean_action"], color="gray", ls="--", lw=1, label="constant mean action")
        ax.set_xticks(xs, [textwrap.fill(VARIANTS.get(v, v), 14) for v in names], fontsize=7)
        ax.set_ylabel("mean |action - expert's|")
        ax.set_title("offline action error, held-out episodes")
        ax.legend(fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path, help="the run folder (bench/incontext/run.sh's OUT)")
    p.add_argument("--md", type=Path, help="markdown report (default OUT/report.md)")
    p.add_argument("--png", type=Path, help="plot (default OUT/results.png)")
    p.add_argument("--curve-png", type=Path, help="success against samples (default OUT/curve.png)")
    args = p.parse_args()
    unseen, table = split_table(args.out, "unseen")
    seen, _ = split_table(args.out, "seen")
    curve = curve_rows(args.out)
    text = ("## Held-out tasks (one demo each)\n\n" + unseen + "\n## Seen tasks (trained on; new initial states)\n\n" +
            seen + "\n## Offline action error on held-out episodes\n\n" + offline_table(args.out) +
            "\n## Success against training samples\n\n" + curve_table(curve) +
            "\n## Wall time per stage\n\n" + times_table(args.out))
    md = args.md or args.out / "report.md"
    md.write_text(text)
    print(text)
    if table:
        png = args.png or args.out / "results.png"
        offline = args.out / "offline.json"
        plot(table, json.loads(offline.read_text()) if offline.exists() else None, png)
        print(f"wrote {md} and {png}")
    if curve:
        png = args.curve_png or args.out / "curve.png"
        plot_curve(curve, png)
        print(f"wrote {png}")


if __name__ == "__main__":
    main()
