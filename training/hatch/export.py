"""Shipping a trained hatching generator: fp16 weights + model card in daemon/weights/.

The card holds what the daemon needs to rebuild and frame the model (`net`,
`input_size`, `framing`) and the provenance the team brief asks for: data manifest
hash, training command and budget, commit, metrics, and the sha256 of the .pt file.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from daemon.hatch.infer import DEFAULT_FILL, ink_bbox, ink_of
from daemon.models.hatch_nets import build_generator, count_parameters
from daemon.weights import WEIGHTS_DIR, sha256_file
from training.hatch.dataset import read_grey, read_manifest
from training.hatch.train import generator_state
from training.provenance import git_commit

MAX_WEIGHTS_BYTES = 30 * 1024 * 1024


def measure_framing(data_root: Path, ids: list[str], size: int, limit: int = 400) -> dict:
    """Median (box long side / frame side) and box centre over training contours."""
    entries = {e.id: e for e in read_manifest(data_root)}
    fills, centres = [], []
    for i in ids[:: max(1, len(ids) // limit)]:
        e = entries.get(i)
        if e is None:
            continue
        try:
            cnt = read_grey(e.folder / "cnt.png", size)
        except ValueError:
            continue
        box = ink_bbox(ink_of(cnt))
        if box is None:
            continue
        y0, y1, x0, x1 = box
        fills.append(max(y1 - y0, x1 - x0) / size)
        centres.append(((y0 + y1) / 2 / size, (x0 + x1) / 2 / size))
    if not fills:
        return {"fill": DEFAULT_FILL, "center": [0.5, 0.5], "samples": 0}
    c = np.median(np.array(centres), axis=0)
    return {
        "fill": round(float(np.median(fills)), 4),
        "center": [round(float(c[0]), 4), round(float(c[1]), 4)],
        "samples": len(fills),
    }


DESCRIPTIONS = {
    "dm": "SHAD3S direct model (thesis §4.5): U-Net generator (contour, gnomon hint, "
    "4 tone textures -> sketch), trained with a 70x70 PatchGAN, L1 x100 + GAN",
    "sp": "SHAD3S split model (thesis Eq. 4.5): G1 (contour, gnomon hint -> highlight, "
    "midtone, shade, shadow masks), G2 (masks, 4 tone textures -> sketch), two 70x70 "
    "PatchGANs, L1 x100 on the sketch + cross-entropy x100 on the masks + GAN",
    "se": "SHAD3S split model with squeeze-and-excitation gates on the decoders (thesis §4.5)",
}


def describe(variant: str, run: str) -> str:
    """The model card's one-line description of a variant's generator (or its L1 twin)."""
    if run != "gan":
        return "L1-only U-Net baseline (same generator, no discriminator)"
    return DESCRIPTIONS.get(variant, f"SHAD3S {variant} model")


def export(
    ckpt: Path,
    name: str,
    run: str = "gan",
    data_root: Path | None = None,
    command: str = "",
    metrics: dict[str, Any] | None = None,
    weights_dir: Path | None = None,
) -> Path:
    """Write `<name>.pt` (fp16 state dict) and `<name>.json`; return the card's path."""
    state, net, meta = generator_state(ckpt, run)
    cfg = meta["config"]
    gen = build_generator(net)
    gen.load_state_dict(state)  # proves the state matches the architecture before shipping
    half = {k: v.half() if v.is_floating_point() else v for k, v in gen.state_dict().items()}
    wdir = Path(weights_dir or WEIGHTS_DIR)
    wdir.mkdir(parents=True, exist_ok=True)
    pt = wdir / f"{name}.pt"
    torch.save(half, pt)
    if pt.stat().st_size > MAX_WEIGHTS_BYTES:
        raise RuntimeError(f"{pt} is {pt.stat().st_size / 2**20:.1f} MB, over the 30 MB limit")
    root = Path(data_root or cfg["data"])
    manifest = root / "manifest.jsonl"
    ids = list(meta["train_ids"])
    repo = Path(__file__).resolve().parents[2]
    card = {
        "name": name,
        "variant": net.variant,
        "description": describe(net.variant, run),
        "net": net.as_dict(),
        "parameters": count_parameters(gen),
        "input_size": int(cfg["size"]),
        "framing": measure_framing(root, ids, int(cfg["size"])),
        "dtype": "float16",
        "data": {
            "root": str(root),
            "manifest_sha256": sha256_file(manifest) if manifest.exists() else None,
            "train_samples": len(ids),
            "train_ids_sha256": hashlib.sha256("\n".join(ids).encode()).hexdigest(),
            "split": cfg["split"],
        },
        "training": {
            "run": run,
            "iterations": int(meta["iteration"]),
            "minutes": round(float(meta["elapsed"]) / 60, 1),
            "batch": cfg["batch"],
            "lr": cfg["lr"],
            "beta1": cfg["beta1"],
            "lambda_l1": cfg["lambda_l1"],
            "lambda_tone": cfg.get("lambda_tone", 0.0),  # the last leg's, when it was resumed
            "gan_mode": cfg.get("gan_mode", "vanilla"),
            "curriculum": cfg["curriculum"],
            "command": command,
            "checkpoint": str(ckpt),
        },
        "commit": git_commit(repo),
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "metrics": metrics or {},
        "sha256": sha256_file(pt),
    }
    path = wdir / f"{name}.json"
    path.write_text(json.dumps(card, indent=2) + "\n")
    return path


def update_card_metrics(
    name: str, metrics: dict[str, Any], weights_dir: Path | None = None
) -> Path:
    """Merge evaluation results into an existing card (the sha256 stays the weights')."""
    path = Path(weights_dir or WEIGHTS_DIR) / f"{name}.json"
    card = json.loads(path.read_text())
    card.setdefault("metrics", {}).update(metrics)
    path.write_text(json.dumps(card, indent=2) + "\n")
    return path
