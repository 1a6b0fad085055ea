"""Figs 3.6-3.7: validation IoU and log-scale loss against step, one line per run."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any


def read_metrics(run: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(training records, validation records) of a run's metrics.jsonl."""
    path = run / "metrics.jsonl" if run.is_dir() else run
    train, val = [], []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # a line cut short by a crash
        (val if "val" in rec else train).append(rec)
    return train, val


def _label(run: Path) -> str:
    cfg = run / "config.json"
    if cfg.exists():
        data = json.loads(cfg.read_text())
        net = data["net"]
        return f"({net['k1']} {net['k2']} {net['d']} {net['r']}) {data['loss']['kind']}"
    return run.name


def plot_runs(runs: list[Path], out_dir: Path, prefix: str = "") -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    fig_iou, ax_iou = plt.subplots(figsize=(6, 4), dpi=100)
    fig_loss, ax_loss = plt.subplots(figsize=(6, 4), dpi=100)
    labels = [_label(run) for run in runs]
    if len(set(labels)) < len(labels):  # legs of one net: tell them apart by run
        labels = [run.name for run in runs]
    for run, label in zip(runs, labels, strict=True):
        _, val = read_metrics(run)
        if not val:
            continue
        steps = [r["step"] for r in val]
        (mean_line,) = ax_iou.plot(
            steps, [100 * r["val"]["miou"] for r in val], label=f"{label} mIoU"
        )
        looks = val[-1]["val"].get("looks", {})  # data.val_looks: one thin line per look
        for look, dash in zip(looks, (":", (0, (5, 1, 1, 1)), (0, (1, 3))), strict=False):
            ax_iou.plot(
                steps,
                [
                    100 * r["val"].get("looks", {}).get(look, {}).get("miou", float("nan"))
                    for r in val
                ],
                linestyle=dash,
                linewidth=0.8,
                color=mean_line.get_color(),
                label=f"{label} mIoU, {look}",
            )
        ax_iou.plot(
            steps, [100 * r["val"]["iou_vertex"] for r in val], "--", label=f"{label} vertex IoU"
        )
        (line,) = ax_loss.semilogy(
            steps, [r["val"]["loss"] for r in val], label=f"{label} objective"
        )
        ax_loss.semilogy(
            steps,
            [r["val"]["xent"] for r in val],
            "--",
            color=line.get_color(),
            label=f"{label} plain xent",
        )
    ax_iou.set(xlabel="step", ylabel="validation IoU (%)", title="Validation IoU (cf. Fig. 3.6)")
    ax_loss.set(
        xlabel="step",
        ylabel="validation loss (log scale)",
        title="Validation loss (cf. Fig. 3.7)",
    )
    for ax in (ax_iou, ax_loss):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    paths = [out_dir / f"{prefix}val_iou.png", out_dir / f"{prefix}val_loss.png"]
    fig_iou.tight_layout()
    fig_iou.savefig(paths[0])
    fig_loss.tight_layout()
    fig_loss.savefig(paths[1])
    plt.close(fig_iou)
    plt.close(fig_loss)
    return paths


if __name__ == "__main__":
    # python -m training.seg.plots OUT_DIR RUN [RUN ...]
    if len(sys.argv) < 3:
        print("usage: python -m training.seg.plots OUT_DIR RUN_DIR [RUN_DIR ...]", file=sys.stderr)
        sys.exit(2)
    for p in plot_runs([Path(a) for a in sys.argv[2:]], Path(sys.argv[1]), prefix="seg_"):
        print(p)
