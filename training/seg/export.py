"""Export a train-seg checkpoint as shipped weights: fp16 `daemon/weights/<name>.pt` + model card.

    python -m training.seg.export --checkpoint data/runs/seg/cpu-7343-mwx/best.pt \
        --eval out/eval-seg/metrics.json --name seg

The card records the data, the training command, the commit the run trained at (and the one
the card was written at), the held-out metrics from `dhi eval-seg` and the sha256 of the
weights file.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import torch

from daemon.weights import WEIGHTS_DIR, sha256_file
from training.provenance import git_commit
from training.seg import checkpoint

MAX_BYTES = 10 * 1024 * 1024


def parent_training(path: Path) -> dict[str, Any]:
    """What the checkpoint a run was fine-tuned from says about its own training."""
    try:
        ck = checkpoint.load_init(path)
    except checkpoint.CheckpointError as exc:
        return {"checkpoint": str(path), "error": str(exc)}
    if "shipped" in ck:  # shipped weights: their card tells their history
        card = ck["shipped"]
        return {
            "checkpoint": str(path),
            "sha256": card.get("sha256"),
            "command": card.get("command"),
            "commit": card.get("commit"),
            "training": card.get("training", {}),
            "test": card.get("metrics", {}).get("test", {}).get("overall", {}),
        }
    cfg = ck.get("config", {})
    return {
        "checkpoint": str(path),
        "run": cfg.get("run", {}).get("name"),
        "steps": ck.get("step"),
        "wall_minutes": round(ck.get("elapsed_s", 0.0) / 60, 1),
        "optimiser": cfg.get("optim", {}),
        "validation_best": ck.get("best", {}),
    }


def export(
    ck_path: Path,
    name: str,
    eval_json: Path | None,
    command: str,
    out_dir: Path = WEIGHTS_DIR,
    vertex_threshold: float | None = None,
) -> dict[str, Any]:
    ck = checkpoint.load(ck_path)
    cfg = ck.get("config", {})
    # Read what the run started from before writing: fine-tuning the shipped weights and
    # exporting over them would otherwise describe the new file as its own parent.
    init = cfg.get("run", {}).get("init_from")
    parent = {"init_from": parent_training(Path(init))} if init else {}
    # And the code's commit: once the new weights are written the tree reads "-dirty".
    card_commit = git_commit()
    state = {k: (v.half() if v.is_floating_point() else v) for k, v in ck["model"].items()}
    out_dir.mkdir(parents=True, exist_ok=True)
    pt = out_dir / f"{name}.pt"
    torch.save(state, pt)
    if pt.stat().st_size > MAX_BYTES:
        raise SystemExit(f"{pt} is {pt.stat().st_size / 1e6:.1f} MB, over the 10 MB limit")
    metrics: dict[str, Any] = {"validation_best": ck.get("best", {})}
    if eval_json is not None:
        ev = json.loads(eval_json.read_text())
        model = ev["models"][0]
        metrics["test"] = {
            "split": ev["split"],
            "samples": ev["samples"],
            "overall": model["metrics"]["all"],
            "groups": {k: v for k, v in model["metrics"].items() if k != "all"},
        }
    targets = {"miou": 0.98, "iou_vertex": 0.90, "vertex_recall": 0.98}  # issue's goals
    overall = metrics.get("test", {}).get("overall", {})
    card = {
        "name": name,
        "variant": "fp16",
        "task": "per-pixel background/edge/vertex segmentation of line drawings (thesis §3.3.1)",
        "net": ck["spec"],
        "loss": cfg.get("loss", {}).get("kind", "?"),
        "input": "H×W uint8 grey, dark ink on white; net input 1 - gray/255; pad with white",
        "classes": ["background", "edge", "vertex"],
        "data": {
            "sources": cfg.get("data", {}).get("sources"),
            "generator": "training.lines (Hershey single-stroke fonts, KanjiVG, procedural doodles)",
            "canvas": cfg.get("data", {}).get("size"),
            "train_crop": cfg.get("data", {}).get("crop"),
            "pen_width_px": [1.0, 10.0],
            "faint_ink_share": cfg.get("data", {}).get("faint_ink", 0.0),
            "uneven_light_share": cfg.get("data", {}).get("uneven_light", 0.0),
            "validation_looks": cfg.get("data", {}).get("val_looks", ["usual"]),
            "splits": "seeded by source drawing id (training.lines.splits)",
        },
        "training": {
            "steps": ck["step"],
            "epochs_started": ck["epoch"] + 1,
            "crops_seen": ck["step"] * cfg.get("optim", {}).get("batch", 0),
            "wall_minutes": round(ck.get("elapsed_s", 0.0) / 60, 1),
            "optimiser": cfg.get("optim", {}),
            "hardware": f"{cfg.get('run', {}).get('device', 'cpu')}, "
            f"{cfg.get('run', {}).get('threads', 1)} torch thread(s)",
        },
        "command": command,
        # The code the run trained with (recorded at its start); the card is written later.
        "commit": ck.get("commit") or git_commit(),
        "card_commit": card_commit,
        # A fine-tuned run starts from another run's weights: record that run too.
        **parent,
        "metrics": metrics,
        "targets": {
            k: {"goal": v, "measured": overall.get(k), "met": bool(overall.get(k, 0) >= v)}
            for k, v in targets.items()
        },
        "sha256": sha256_file(pt),
        "bytes": pt.stat().st_size,
    }
    if vertex_threshold is not None:
        # The graph stage reads this net's vertex islands at this level (daemon/vector/segment.py
        # Segmenter.vertex_threshold), chosen on the validation split through the vectoriser.
        card["graph"] = {"vertex_threshold": vertex_threshold}
    (out_dir / f"{name}.json").write_text(json.dumps(card, indent=2) + "\n")
    return card


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.seg.export")
    p.add_argument("--checkpoint", required=True, type=Path)
    p.add_argument("--name", default="seg")
    p.add_argument("--eval", type=Path, default=None, help="metrics.json written by dhi eval-seg")
    p.add_argument("--command", default="dhi train-seg --config training/seg/configs/cpu.toml")
    p.add_argument(
        "--vertex-threshold",
        type=float,
        default=None,
        help="the p_vertex level the graph stage should read this net at (default 0.5)",
    )
    args = p.parse_args(argv)
    try:
        card = export(
            args.checkpoint,
            args.name,
            args.eval,
            args.command,
            vertex_threshold=args.vertex_threshold,
        )
    except checkpoint.CheckpointError as exc:
        print(f"export: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {WEIGHTS_DIR / (args.name + '.pt')} ({card['bytes']} bytes, sha256 {card['sha256'][:12]}…)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
