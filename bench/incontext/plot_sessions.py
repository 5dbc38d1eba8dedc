"""Success against cumulative training samples across sessions (training continues with --init from the bundled
checkpoint each session): docs/curve_sessions.csv -> docs/curve.png, with 95% Wilson intervals, since 40-80
trials per point leave a wide band.

    python -m bench.incontext.plot_sessions docs/curve_sessions.csv docs/curve.png \
        --reference "no model: demo tracked, held-out (85%)=85"     # replay_baseline.py's figure, as a line

CSV columns: session, step (within the session's run), samples (cumulative over all sessions), heldout_wins,
heldout_trials, seen_wins, seen_trials (from `bench/incontext/report.py`'s curve table of each session's run; 0
trials: not evaluated on that split). A session whose runs branch from an earlier point shares its sample count.
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path


def wilson(wins: int, n: int, z: float = 1.96) -> tuple[float, float, float]:
    """(rate, low, high) in percent."""
    p = wins / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return 100 * p, 100 * max(0.0, centre - half), 100 * min(1.0, centre + half)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("csv", type=Path)
    p.add_argument("png", type=Path)
    p.add_argument("--reference", action="append", default=[], metavar="LABEL=PCT",
                   help="a no-model reference drawn as a line (e.g. replay_baseline.py's tracking), repeatable")
    args = p.parse_args()
    rows = list(csv.DictReader(args.csv.open()))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    # runs branch (each session continues from the bundled checkpoint): lines join the points of one session only
    for split, label, marker, line, colour in (("heldout", "held-out tasks (one demo)", "o", "-", "tab:blue"),
                                               ("seen", "seen tasks", "s", "--", "tab:orange")):
        for k, session in enumerate(dict.fromkeys(r["session"] for r in rows)):
            pts = [(int(r["samples"]), *wilson(int(r[f"{split}_wins"]), int(r[f"{split}_trials"]))) for r in rows
                   if r["session"] == session and int(r[f"{split}_trials"])]  # 0 trials: that split not evaluated
            if not pts:
                continue
            err = [[q[1] - q[2] for q in pts], [q[3] - q[1] for q in pts]]
            ax.errorbar([q[0] for q in pts], [q[1] for q in pts], yerr=err, marker=marker, ls=line, color=colour,
                        capsize=3, label=label if k == 0 else None)
    starts: dict[int, list[str]] = {}
    for session in dict.fromkeys(r["session"] for r in rows):
        starts.setdefault(min(int(r["samples"]) for r in rows if r["session"] == session), []).append(session)
    for first, names in starts.items():  # branches of one start (screening runs) share a line: name the sessions
        ax.axvline(first, color="grey", lw=0.5, alpha=0.5)
        sessions = dict.fromkeys(" ".join(n.split()[:2]) for n in names)
        ax.text(first, 97, " " + ", ".join(sessions) + (f" ({len(names)} runs)" if len(names) > 1 else ""),
                fontsize=7, va="top", ha="right", rotation=90, color="grey")
    ax.axhline(75, color="tab:green", lw=0.8, ls=":", label="goal, seen (75%, issue 23)")
    ax.axhline(40, color="tab:red", lw=0.8, ls=":", label="goal, held-out (40%)")
    for ref in args.reference:
        label, _, pct = ref.rpartition("=")
        ax.axhline(float(pct), color="black", lw=0.8, ls="-.", alpha=0.6, label=label)
    ax.set_xlabel("training samples, cumulative over sessions")
    ax.set_ylabel("success (%), 95% Wilson interval")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, 0.9))
    ax.set_title("ContextFlow (cpu preset, 3.4 M parameters) on LIBERO, 2-core CPU", fontsize=10)
    fig.tight_layout()
    args.png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.png, dpi=120)
    print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
