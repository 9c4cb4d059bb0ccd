"""The learning curves of a run: ``curves.csv`` / ``curves.json`` (one row per epoch, row 0 the untrained network)
and ``curves.png`` (matplotlib Agg, no pyplot state)."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

__all__ = ["plot_curves", "write_curves"]


def write_curves(run: Path, rows: list[dict]) -> None:
    from seqampc.utils.io import atomic_write_text

    buf = io.StringIO()
    base = ["epoch", "train_loss", "val_loss", "lr", "wall_time"]
    names = base + [k for k in rows[0] if k not in base]  # + the loss components when a penalty is on
    w = csv.DictWriter(buf, fieldnames=names, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in r.items()})
    atomic_write_text(run / "curves.csv", buf.getvalue())
    atomic_write_text(run / "curves.json", json.dumps(rows, indent=0))


def plot_curves(run, rows: list[dict], best_epoch: int | None = None, title: str = "", loss: str = "mse") -> Path:
    """``curves.png``: train and validation loss (log scale) over epochs (matplotlib Agg, no pyplot state); with
    the loss components in the rows (a feasibility penalty on), a second panel shows them and the validation
    share of feasible nominal rollouts."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    parts = "val_feasible" in rows[0]
    fig = Figure(figsize=(6, 7 if parts else 4), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(2 if parts else 1, 1, 1)
    ep = [r["epoch"] for r in rows]
    ax.semilogy(ep, [r["train_loss"] for r in rows], label="train")
    ax.semilogy(ep, [r["val_loss"] for r in rows], label="validation")
    if best_epoch is not None:
        ax.axvline(best_epoch, color="k", lw=0.8, ls="--", label=f"best (epoch {best_epoch})")
    ax.set_xlabel("epoch")
    ax.set_ylabel(f"{loss.upper()} (normalised target)")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    if parts:
        _plot_parts(fig.add_subplot(2, 1, 2), ep, rows)
    fig.tight_layout()
    path = Path(run) / "curves.png"
    fig.savefig(path)
    return path


def _plot_parts(ax, ep, rows) -> None:
    """The penalty components (train solid, validation dashed; symlog: the cost term may be negative) and, on
    a twin axis, the validation share of proposals with a feasible nominal rollout."""
    from seqampc.training.feasibility import PARTS

    for i, name in enumerate(PARTS):
        for split, ls in (("train", "-"), ("val", "--")):
            ax.plot(ep, [r[f"{split}_{name}"] for r in rows], ls=ls, color=f"C{i}", label=f"{split} {name}")
    ax.set_yscale("symlog", linthresh=1e-4)
    ax.set_xlabel("epoch")
    ax.set_ylabel("penalty (unweighted)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    tw = ax.twinx()
    tw.plot(ep, [100 * r["val_feasible"] for r in rows], color="k", lw=1.2, label="val feasible rollouts")
    tw.set_ylim(0, 100)
    tw.set_ylabel("val feasible nominal rollouts [%]")
    tw.legend(fontsize=7, loc="upper right")
