"""`dhi synth-preview`: a grid of samples in the layout of the thesis's Fig. 4.4.

Columns left to right: CNT, ILL, HI, MID, SHA, SHW, SK, DIF; one row per sample.
"""

from __future__ import annotations

import random
from pathlib import Path

import cv2
import numpy as np

from daemon.imageio import load_image, save_png, to_gray_on_white
from training.hatch_data import manifest

COLUMNS = (
    ("CNT", "cnt"),
    ("ILL", "ill"),
    ("HI", "hi"),
    ("MID", "mid"),
    ("SHA", "sha"),
    ("SHW", "shw"),
    ("SK", "sk"),
    ("DIF", "dif"),
)


class PreviewError(ValueError):
    pass


def pick(root: Path, rows: int, seed: int = 0) -> list[dict]:
    """Up to `rows` samples, spread over the subsets present (seeded)."""
    records = manifest.read_jsonl(root / manifest.MANIFEST)
    if not records:
        raise PreviewError(
            f"{root} has no {manifest.MANIFEST} with samples; run `dhi synth --out {root}` first"
        )
    rng = random.Random(seed)
    by_subset: dict[int, list[dict]] = {}
    for r in records:
        by_subset.setdefault(int(r["subset"]), []).append(r)
    for v in by_subset.values():
        rng.shuffle(v)
    chosen: list[dict] = []
    while len(chosen) < rows and any(by_subset.values()):
        for k in sorted(by_subset):
            if by_subset[k] and len(chosen) < rows:
                chosen.append(by_subset[k].pop())
    return chosen


def grid(root: Path, rows: int = 6, cell: int = 128, seed: int = 0) -> np.ndarray:
    samples = pick(root, rows, seed)
    header = 22
    gap = 4
    width = len(COLUMNS) * (cell + gap) + gap
    height = header + len(samples) * (cell + gap) + gap
    out = np.full((height, width), 255, np.uint8)
    for c, (label, _) in enumerate(COLUMNS):
        x = gap + c * (cell + gap)
        (tw, _), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
        cv2.putText(
            out, label, (x + (cell - tw) // 2, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, 0, 1, cv2.LINE_AA
        )
    for r, rec in enumerate(samples):
        y = header + gap + r * (cell + gap)
        for c, (_, name) in enumerate(COLUMNS):
            img = to_gray_on_white(load_image(root / rec["path"] / f"{name}.png"))
            img = cv2.resize(img, (cell, cell), interpolation=cv2.INTER_AREA)
            x = gap + c * (cell + gap)
            out[y : y + cell, x : x + cell] = img
            cv2.rectangle(out, (x - 1, y - 1), (x + cell, y + cell), 200, 1)
    return out


def write_preview(root: Path, out: Path, rows: int = 6, cell: int = 128, seed: int = 0) -> Path:
    return save_png(out, grid(root, rows, cell, seed))
