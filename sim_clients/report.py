"""`contextflow-report`: one self-contained report.html over the results.json files contextflow-eval writes.

    contextflow-eval ... --video runs/milk/videos --out runs/milk
    contextflow-report runs/milk runs/milk_moved --out report.html

The page holds the success table per task and pooled (per run, and over all runs when there are several), the
success rate by how far each trial's objects were moved (an inline SVG; --move-target / --move-destination record
each trial's move, an unmoved trial is at 0 cm) and every trial's video (the demo left, the rollout right, as
contextflow-eval --video writes them) with its outcome, filterable by success / failure. Videos and contact sheets
are embedded as data: URIs and nothing is fetched: the file can be mailed or opened offline.

A DIR is a folder with a results.json or one holding such folders (searched below it). results.json does not name
the video folder: a trial's mp4 is looked up by contextflow-eval's file name in --videos, the run's folder and its
videos/ subfolder.
"""

from __future__ import annotations

import argparse
import base64
import html
import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from ..protocol.cli_help import HelpFormatter
from .evaluate import markdown_table, sheet_name, video_name

RESULTS = "results.json"
MAX_BARS = 8  # up to this many distinct displacements get a bar each; more are binned by BIN_CM
BIN_CM = 5.0


@dataclass
class Run:
    """One results.json: its folder and what contextflow-eval wrote."""
    name: str
    folder: Path
    results: dict


@dataclass
class Trial:
    run: str
    task_id: str
    episode: int
    success: bool
    steps: int
    moved_cm: float  # the largest move of the trial's objects (target or destination); 0: unmoved
    note: str  # a diverged sim's error, else ""
    video: Path | None


def load_runs(paths: list[str | Path]) -> list[Run]:
    """Each path: a results.json, a folder with one, or a folder whose subfolders hold them (sorted). A run is named
    by its folder below the folder all runs share (a single run: its folder's name)."""
    files = []
    for path in map(Path, paths):
        found = [path] if path.is_file() else [path / RESULTS] if (path / RESULTS).is_file() else sorted(
            path.rglob(RESULTS))
        if not found:
            raise FileNotFoundError(f"{path}: no {RESULTS} in it or below it (contextflow-eval --out writes one)")
        files += found
    folders = [f.resolve().parent for f in files]
    common = Path(os.path.commonpath(folders))
    return [Run(str(d.relative_to(common)) if d != common else d.name, d, json.loads(f.read_text()))
            for d, f in zip(folders, files)]


def moved_cm(episode: dict) -> float:
    return max((float(m.get("distance_cm", 0.0)) for m in (episode.get("moved") or {}).values()), default=0.0)


def find_file(run: Run, video_dirs: list[Path], name: str) -> Path | None:
    for folder in (*video_dirs, run.folder, run.folder / "videos"):
        if (folder / name).is_file():
            return folder / name
    return None


def trials_of(run: Run, video_dirs: list[Path]) -> list[Trial]:
    out = []
    for task in run.results["tasks"]:
        for e in task["episodes"]:
            video = find_file(run, video_dirs, video_name(run.results["suite"], task["id"], task["task"],
                                                          e["episode"]))
            out.append(Trial(run.name, task["id"], e["episode"], bool(e["success"]), e["steps"], moved_cm(e),
                             e.get("physics_error", ""), video))
    return out


def displacement_bars(trials: list[Trial]) -> list[tuple[str, int, int]]:
    """(label, successes, trials) per displacement: one bar per distinct distance (to 0.1 cm) when there are at
    most MAX_BARS, else 0 cm alone and BIN_CM-wide bins (lo, hi]."""
    binned = len({round(t.moved_cm, 1) for t in trials}) > MAX_BARS
    groups: dict[float, list[Trial]] = {}
    for t in trials:
        d = round(t.moved_cm, 1)
        groups.setdefault(math.ceil(d / BIN_CM) * BIN_CM if binned else d, []).append(t)

    def label(d: float) -> str:
        return f"{d - BIN_CM:g}-{d:g} cm" if binned and d > 0 else f"{d:g} cm"

    return [(label(d), sum(t.success for t in g), len(g)) for d, g in sorted(groups.items())]


def svg_plot(bars: list[tuple[str, int, int]], width: int = 560, height: int = 260) -> str:
    """Success rate per displacement as bars, each labelled successes/trials; the y axis 0-100 %."""
    left, bottom, top = 48, 40, 20
    plot_h, slot = height - bottom - top, (width - left - 10) / max(len(bars), 1)
    parts = [f'<svg id="displacement-plot" xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
             f'role="img" aria-label="success rate by displacement">']
    for pct in (0, 50, 100):
        y = top + plot_h * (1 - pct / 100)
        parts.append(f'<line x1="{left}" x2="{width - 10}" y1="{y:.1f}" y2="{y:.1f}" stroke="#ccc"/>'
                     f'<text x="{left - 6}" y="{y + 4:.1f}" text-anchor="end">{pct}%</text>')
    for i, (label, wins, n) in enumerate(bars):
        h = plot_h * wins / max(n, 1)
        x = left + i * slot + slot * 0.15
        parts.append(f'<rect class="bar" data-successes="{wins}" data-trials="{n}" x="{x:.1f}" '
                     f'y="{top + plot_h - h:.1f}" width="{slot * 0.7:.1f}" height="{max(h, 1):.1f}" fill="#2c7fb8"/>'
                     f'<text x="{x + slot * 0.35:.1f}" y="{top + plot_h - h - 4:.1f}" text-anchor="middle">'
                     f'{wins}/{n}</text>'
                     f'<text x="{x + slot * 0.35:.1f}" y="{height - bottom + 16}" text-anchor="middle">'
                     f'{html.escape(label)}</text>')
    parts.append(f'<text x="{left + (width - left) / 2:.0f}" y="{height - 6}" text-anchor="middle">'
                 "object moved from where the layout puts it (the larger of target and destination)</text></svg>")
    return "".join(parts)


def summary(run: Run) -> str:
    """What acted and how: results.md's title and settings lines (contextflow-eval's own wording)."""
    title, _, settings = markdown_table(run.results).splitlines()[:3]
    return f"{title.removeprefix('# ')}; {settings}"


def count_cell(wins: int, n: int) -> str:
    return f'<td class="count" data-successes="{wins}" data-trials="{n}">{wins}/{n}</td><td>{wins / max(n, 1):.0%}</td>'


def table(runs: list[Run]) -> str:
    e = html.escape
    rows = ["<table><tr><th>run</th><th>task</th><th>prompt</th><th>success</th><th>rate</th><th>mean steps</th>"
            "<th>demo</th></tr>"]
    for run in runs:
        r = run.results
        for t in r["tasks"]:
            skipped = f" ({len(t['unplaceable'])} unplaceable)" if t.get("unplaceable") else ""
            skipped += f" ({t['physics_errors']} diverged)" if t.get("physics_errors") else ""
            rows.append(f'<tr data-run="{e(run.name)}" data-task="{e(t["id"])}"><td>{e(run.name)}</td>'
                        f'<td>{e(t["id"])}</td><td>{e(t["task"])}{e(skipped)}</td>'
                        f'{count_cell(t["successes"], t["trials"])}<td>{t["mean_steps"]:.0f}</td>'
                        f'<td>{e(t["demo"])}</td></tr>')
        rows.append(f'<tr class="pooled" data-run="{e(run.name)}"><td>{e(run.name)}</td><td colspan="2"><b>pooled</b>'
                    f'</td>{count_cell(r["successes"], r["total_trials"])}<td></td><td></td></tr>')
    if len(runs) > 1:
        wins, n = sum(r.results["successes"] for r in runs), sum(r.results["total_trials"] for r in runs)
        rows.append(f'<tr class="pooled" data-run="all"><td colspan="3"><b>all runs</b></td>{count_cell(wins, n)}'
                    "<td></td><td></td></tr>")
    return "".join(rows) + "</table>"


def data_uri(path: Path, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(path.read_bytes()).decode()}"


def trial_figure(t: Trial) -> str:
    outcome = "success" if t.success else "failure"
    caption = (f"<b class=\"{outcome}\">{outcome}</b> {html.escape(t.run)} | {html.escape(t.task_id)} | trial "
               f"{t.episode} | {t.steps} steps" + (f" | moved {t.moved_cm:g} cm" if t.moved_cm else "")
               + (f" | diverged: {html.escape(t.note[:120])}" if t.note else ""))
    media = (f'<video controls muted loop playsinline preload="auto" src="{data_uri(t.video, "video/mp4")}"></video>'
             if t.video else '<p class="missing">no video (contextflow-eval --video DIR writes one)</p>')
    return f'<figure class="trial" data-outcome="{outcome}">{media}<figcaption>{caption}</figcaption></figure>'


def contact_sheets(runs: list[Run], video_dirs: list[Path]) -> str:
    out = []
    for run in runs:
        for task in run.results["tasks"]:
            sheet = find_file(run, video_dirs, sheet_name(run.results["suite"], task["id"]))
            if sheet:
                out.append(f'<figure><img alt="contact sheet" src="{data_uri(sheet, "image/png")}"><figcaption>'
                           f'{html.escape(run.name)} | {html.escape(task["id"])}</figcaption></figure>')
    return "".join(out)


STYLE = """body{font:14px system-ui,sans-serif;margin:24px;color:#222}table{border-collapse:collapse;margin:8px 0}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}tr.pooled{background:#f3f3f3}svg text{font-size:12px}
.trials{display:flex;flex-wrap:wrap;gap:16px}figure{margin:0}figure.trial{max-width:560px}
[hidden]{display:none!important}.success{color:#282}.failure{color:#c22}button[aria-pressed=true]{font-weight:bold}
img{max-width:100%}"""

FILTER_JS = """for (const b of document.querySelectorAll('button[data-show]')) b.addEventListener('click', () => {
  for (const f of document.querySelectorAll('figure.trial'))
    f.hidden = b.dataset.show !== 'all' && f.dataset.outcome !== b.dataset.show;
  for (const o of document.querySelectorAll('button[data-show]')) o.setAttribute('aria-pressed', String(o === b));
});"""


def render(runs: list[Run], video_dirs: list[Path] = ()) -> str:
    """The whole page, as one string."""
    trials = [t for run in runs for t in trials_of(run, list(video_dirs))]
    wins = sum(t.success for t in trials)
    settings = "".join(f"<li><b>{html.escape(run.name)}</b>: {html.escape(summary(run))}</li>" for run in runs)
    buttons = "".join(f'<button data-show="{k}" aria-pressed="{str(k == "all").lower()}">{k} ({n})</button>'
                      for k, n in (("all", len(trials)), ("success", wins), ("failure", len(trials) - wins)))
    missing = sum(t.video is None for t in trials)
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><link rel="icon" href="data:,">'
            f"<title>contextflow evaluation report</title><style>{STYLE}</style></head><body>"
            f"<h1>Evaluation report</h1><ul>{settings}</ul><h2>Success</h2>{table(runs)}"
            f"<h2>Success by displacement</h2>{svg_plot(displacement_bars(trials))}"
            f"<h2>Trials</h2><p>the demo left, the rollout right, every control step"
            + (f"; {missing} trials have no video" if missing else "") + f"</p><p>{buttons}</p>"
            f'<div class="trials">{"".join(trial_figure(t) for t in trials)}</div>'
            f"<h2>Contact sheets</h2>{contact_sheets(runs, list(video_dirs)) or '<p>none</p>'}"
            f"<script>{FILTER_JS}</script></body></html>")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="contextflow-report", description=__doc__.splitlines()[0],
                                formatter_class=HelpFormatter, epilog=__doc__)
    p.add_argument("dirs", nargs="+", metavar="DIR", help="contextflow-eval --out folders (or folders holding them)")
    p.add_argument("--out", default="report.html", help="the page to write")
    p.add_argument("--videos", action="append", metavar="DIR", help="where contextflow-eval --video wrote the "
                   "mp4s and contact sheets (repeatable); unset: each run's folder and its videos/ subfolder")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        runs = load_runs(args.dirs)
        page = render(runs, [Path(v) for v in args.videos or ()])
    except (FileNotFoundError, ValueError) as exc:  # json's errors are ValueErrors
        print(f"contextflow-report: {exc}", file=sys.stderr)
        return 2
    except KeyError as exc:
        print(f"contextflow-report: a results.json lacks {exc} (not one contextflow-eval wrote?)", file=sys.stderr)
        return 2
    Path(args.out).write_text(page)
    print(f"wrote {args.out}: {len(runs)} runs, {len(page) / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
