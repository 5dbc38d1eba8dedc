"""The loss curve: loss.csv (step, loss, lr, samples_per_s, elapsed_s, then loss_d0.. per action dim) and loss.png
(matplotlib, Agg). The per-dim columns show what the total hides (a noisy label dim at its floor, an underfit one)."""

from __future__ import annotations

import csv
from pathlib import Path

FIELDS = ("step", "loss", "lr", "samples_per_s", "elapsed_s")


def _dim_keys(rows: list[dict]) -> list[str]:
    """The per-dim loss columns present (loss_d0, loss_d1, ...), in dim order."""
    return sorted({k for r in rows for k in r if k.startswith("loss_d")}, key=lambda k: int(k[6:]))


def write_csv(rows: list[dict], path: Path) -> None:
    tmp = Path(str(path) + ".tmp")
    extra = _dim_keys(rows)
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[*FIELDS, *extra])
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k) for k in (*FIELDS, *extra)})
    tmp.replace(path)


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: int(v) if k == "step" else float(v) for k, v in r.items() if v not in (None, "")}
                for r in csv.DictReader(f)]


def write_png(rows: list[dict], path: Path, title: str = "training loss") -> None:
    if not rows:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    steps = [r["step"] for r in rows]
    ax.plot(steps, [r["loss"] for r in rows], lw=1.6, color="k", label="loss")
    dims = _dim_keys(rows)
    for k in dims:
        ax.plot(steps, [r.get(k, float("nan")) for r in rows], lw=0.7, alpha=0.8, label=f"dim {k[6:]}")
    if dims:
        ax.legend(fontsize=6, ncol=4)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
