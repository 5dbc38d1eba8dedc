"""The loss curve: loss.csv (step, loss, lr, samples_per_s, elapsed_s, then loss_d0.. per action dim, then the
training-only heads' aux_pos, aux_role, aux_objectness when they train (train/aux.py), then val_loss and
val_loss_d0.. on the rows where the validation loss was measured) and loss.png (matplotlib, Agg); optionally the
same rows as TensorBoard scalars. The per-dim columns show what the total hides (a noisy label dim at its floor, an
underfit one); the validation loss shows overfitting the training loss cannot."""

from __future__ import annotations

import csv
from pathlib import Path

FIELDS = ("step", "loss", "lr", "samples_per_s", "elapsed_s")


def _dim_keys(rows: list[dict], prefix: str = "loss_d") -> list[str]:
    """The per-dim loss columns present (loss_d0, loss_d1, ... or val_loss_d0, ...), in dim order."""
    return sorted({k for r in rows for k in r if k.startswith(prefix)}, key=lambda k: int(k[len(prefix):]))


def _val_keys(rows: list[dict]) -> list[str]:
    return (["val_loss"] if any("val_loss" in r for r in rows) else []) + _dim_keys(rows, "val_loss_d")


def write_csv(rows: list[dict], path: Path) -> None:
    tmp = Path(str(path) + ".tmp")
    extra = _dim_keys(rows) + sorted({k for r in rows for k in r if k.startswith("aux_")}) + _val_keys(rows)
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
    val = [(r["step"], r["val_loss"]) for r in rows if "val_loss" in r]
    if val:
        ax.plot(*zip(*val), lw=1.6, color="tab:red", marker="o", ms=3, label="validation")
    if dims or val:
        ax.legend(fontsize=6, ncol=4)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


class TensorBoard:
    """Each loss row as TensorBoard scalars (train/loss, train/loss_d0.., val/loss.., lr, samples_per_s) in
    `folder`; needs the `tensorboard` package (in the [train] extra)."""

    def __init__(self, folder: Path) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as exc:
            raise ImportError("--tensorboard needs the tensorboard package: pip install tensorboard") from exc
        self.writer = SummaryWriter(log_dir=str(folder))

    def write(self, row: dict) -> None:
        step = int(row["step"])
        for key, value in row.items():
            if key in ("step", "elapsed_s") or value is None:
                continue
            tag = f"val/{key[4:]}" if key.startswith("val_") else key if key in ("lr", "samples_per_s") \
                else f"train/{key}"
            self.writer.add_scalar(tag, float(value), step)
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()
