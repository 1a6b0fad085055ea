"""`dhi eval-seg`: score segmentation nets on the held-out split (Table 3.1 format).

For each model (a train-seg checkpoint or a shipped weights name) it reports
per-class IoU, mean IoU and vertex recall at 3 px per connected component,
overall, per source and per pen-width band, on the same fixed samples for
every model. It writes `table.md`, `metrics.json` and a qualitative grid PNG
(input / ground truth / prediction) per model into --out.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from training.lines.augment import USUAL, HardLooks
from training.lines.sample import SOURCES, LineSample

PEN_BANDS = (
    (1.0, 2.5, "thin 1-2.5 px"),
    (2.5, 5.0, "medium 2.5-5 px"),
    (5.0, 10.01, "thick 5-10 px"),
)
LOSS_NAMES = {"mwx": "MWX", "xent": "XENT", "balanced": "Balanced XENT"}


class EvalError(ValueError):
    pass


@dataclass
class Candidate:
    label: str  # e.g. "Net (7 3 4 3)"
    loss: str  # e.g. "MWX"
    model: torch.nn.Module
    spec: Any
    origin: str


def load_candidate(ref: str) -> Candidate:
    """A checkpoint path (from train-seg) or the name of shipped weights in daemon/weights/."""
    from daemon.models.seg_unet import NetConfigError, NetSpec, SegUNet
    from daemon.weights import WeightsError
    from training.seg import checkpoint

    path = Path(ref)
    if path.suffix == ".pt" or path.exists():
        try:
            ck = checkpoint.load(path)
            spec = NetSpec.from_json(ck["spec"])
            model = SegUNet(spec)
            model.load_state_dict({k: v.float() for k, v in ck["model"].items()})
        except (checkpoint.CheckpointError, NetConfigError, RuntimeError) as exc:
            raise EvalError(str(exc).splitlines()[0]) from None
        loss = ck.get("config", {}).get("loss", {}).get("kind", "?")
        return Candidate(_arch(spec), LOSS_NAMES.get(loss, loss), model.eval(), spec, str(path))
    from daemon.vector.segment import load_net

    try:
        # The shipped weights as fp32 eager torch, as the checkpoints are scored: not the
        # daemon's CPU backend (bf16 on a CPU with native bf16, which takes bf16 inputs).
        model, spec, card = load_net(ref)
    except WeightsError as exc:
        raise EvalError(f"{exc} (give a checkpoint path or a name in daemon/weights/)") from None
    loss = card.get("loss", "?")
    return Candidate(_arch(spec), LOSS_NAMES.get(loss, loss), model.eval(), spec, f"weights:{ref}")


def _arch(spec: Any) -> str:
    if (spec.k1, spec.k2, spec.d, spec.r) == (3, 3, 4, 2) and spec.padded:
        return "Vanilla U-Net (3 3 4 2)"
    return f"Net ({spec.k1} {spec.k2} {spec.d} {spec.r})" + ("" if spec.padded else " valid")


@torch.no_grad()
def predict_labels(
    model: torch.nn.Module, spec: Any, images: np.ndarray, batch: int = 8
) -> np.ndarray:
    """Argmax labels for N×H×W uint8 images, padding with paper to a size the net takes."""
    from daemon.models.seg_unet import image_to_tensor

    n, h, w = images.shape
    ph, pw = spec.valid_size(h), spec.valid_size(w)
    out = np.zeros((n, h, w), dtype=np.uint8)
    for i in range(0, n, batch):
        chunk = np.full((min(batch, n - i), ph, pw), 255, np.uint8)
        chunk[:, :h, :w] = images[i : i + batch]
        logits = model(image_to_tensor(torch.from_numpy(chunk))[:, None])
        out[i : i + batch] = logits.argmax(dim=1)[:, :h, :w].numpy().astype(np.uint8)
    return out


def score_groups(samples: list[LineSample], preds: np.ndarray) -> dict[str, dict[str, float]]:
    from training.seg.metrics import SegScore

    # A fixed key order: overall, each source, each pen band (empty groups are dropped below).
    order = ["all"] + [f"source:{src}" for src in SOURCES] + [f"pen:{b[2]}" for b in PEN_BANDS]
    groups: dict[str, SegScore] = {k: SegScore() for k in order}
    for s, p in zip(samples, preds, strict=True):
        keys = ["all", f"source:{s.source}"]
        for lo, hi, name in PEN_BANDS:
            if lo <= s.pen_width < hi:
                keys.append(f"pen:{name}")
        for k in keys:
            groups.setdefault(k, SegScore()).add(p, s.labels)
    return {k: v.summary() for k, v in groups.items() if v.images or k == "all"}


def qualitative_grid(samples: list[LineSample], preds: np.ndarray, columns: int) -> np.ndarray:
    from training.lines.preview import colour_labels, grid

    # Spread the columns over the sources: the hardest cases differ by source.
    picks = np.linspace(0, len(samples) - 1, columns).round().astype(int)
    rows = [
        [samples[i].image for i in picks],
        [colour_labels(samples[i].labels) for i in picks],
        [colour_labels(preds[i]) for i in picks],
    ]
    return grid(rows)


def pct(v: float) -> str:
    return "n/a" if v != v else f"{100 * v:.2f}%"


def table_md(
    results: list[tuple[Candidate, dict[str, dict[str, float]]]], budget: str, n: int, split: str
) -> str:
    lines = [
        f"Segmentation on the {split} split ({n} samples), cf. Table 3.1",
        "",
        "| Architecture | Loss Function | mIoU | IoU bg | IoU edge | IoU vertex | vertex recall @3px |",
        "|---|---|---|---|---|---|---|",
    ]
    for cand, groups in results:
        a = groups["all"]
        lines.append(
            f"| {cand.label} | {cand.loss} | {pct(a['miou'])} | {pct(a['iou_background'])} | "
            f"{pct(a['iou_edge'])} | {pct(a['iou_vertex'])} | {pct(a['vertex_recall'])} |"
        )
    if budget:
        lines += ["", f"Training budget: {budget}"]
    for cand, groups in results:
        lines += [
            "",
            f"{cand.label} {cand.loss} ({cand.origin}) by source and pen width:",
            "",
            "| Group | images | mIoU | IoU edge | IoU vertex | vertex recall @3px |",
            "|---|---|---|---|---|---|",
        ]
        for key, g in groups.items():
            if key == "all":
                continue
            lines.append(
                f"| {key} | {g['images']} | {pct(g['miou'])} | {pct(g['iou_edge'])} | "
                f"{pct(g['iou_vertex'])} | {pct(g['vertex_recall'])} |"
            )
    return "\n".join(lines) + "\n"


def evaluate_models(
    refs: list[str],
    split: str,
    per_source: int,
    sources: list[str],
    seed: int = 1234,
    looks: HardLooks = USUAL,
) -> tuple[list[LineSample], list[tuple[Candidate, dict[str, dict[str, float]], np.ndarray]]]:
    from tqdm import tqdm

    from training.seg.data import fixed_set

    cands = [load_candidate(r) for r in refs]  # fail on a bad model before the slow part
    samples = fixed_set(split, per_source, sources, seed=seed, looks=looks)
    images = np.stack([s.image for s in samples])
    results = []
    for cand in tqdm(cands, desc="eval-seg", unit="model", disable=len(cands) < 2):
        preds = predict_labels(cand.model, cand.spec, images)
        results.append((cand, score_groups(samples, preds), preds))
    return samples, results


def run_eval(args: argparse.Namespace) -> int:
    from daemon.imageio import save_png
    from training.seg.data import DataConfigError

    sources = [s.strip() for s in args.sources.split(",") if s.strip()]
    bad = [s for s in sources if s not in SOURCES]
    if not sources or bad:
        print(
            f"dhi eval-seg: unknown or missing sources {bad}: use {','.join(SOURCES)}",
            file=sys.stderr,
        )
        return 2
    if args.per_source < 1:
        print(
            f"dhi eval-seg: --per-source {args.per_source} leaves the {args.split} split empty: use >= 1",
            file=sys.stderr,
        )
        return 2
    try:
        looks = HardLooks(
            float(getattr(args, "faint_ink", 0.0)), float(getattr(args, "uneven_light", 0.0))
        )
    except ValueError as exc:
        print(f"dhi eval-seg: {exc}", file=sys.stderr)
        return 2
    torch.set_num_threads(max(1, getattr(args, "threads", 1)))
    refs = args.models or ["seg"]
    try:
        samples, results = evaluate_models(refs, args.split, args.per_source, sources, looks=looks)
    except (EvalError, DataConfigError, ValueError) as exc:
        print(f"dhi eval-seg: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    split = args.split + "".join(
        f", {share:.0%} of it {what}"
        for share, what in (
            (looks.faint_ink, "in faint ink"),
            (looks.uneven_light, "lit unevenly, levelled"),
        )
        if share
    )
    table = table_md([(c, g) for c, g, _ in results], args.budget, len(samples), split)
    (out / "table.md").write_text(table)
    payload = {
        "split": args.split,
        "samples": len(samples),
        "per_source": args.per_source,
        "sources": sources,
        "faint_ink": looks.faint_ink,
        "uneven_light": looks.uneven_light,
        "models": [
            {
                "label": c.label,
                "loss": c.loss,
                "origin": c.origin,
                "spec": c.spec.as_json(),
                "metrics": g,
            }
            for c, g, _ in results
        ],
    }
    (out / "metrics.json").write_text(json.dumps(payload, indent=2))
    if args.grid > 0:
        for i, (_, _, preds) in enumerate(results):
            name = "grid.png" if len(results) == 1 else f"grid_{i}.png"
            save_png(out / name, qualitative_grid(samples, preds, args.grid))
    print(table)
    print(f"wrote {out / 'table.md'}, {out / 'metrics.json'}")
    return 0
