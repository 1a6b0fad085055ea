"""`dhi preview-lines`: a grid PNG of training inputs over their colour-coded labels (Fig. 3.5)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

# Label colours: background white, edge black, vertex red.
PALETTE = np.array([[255, 255, 255], [30, 30, 30], [220, 40, 40]], dtype=np.uint8)


def colour_labels(labels: np.ndarray) -> np.ndarray:
    return PALETTE[np.clip(labels, 0, 2)]


def grid(rows: list[list[np.ndarray]], pad: int = 4) -> np.ndarray:
    """Tile equal-sized H×W×3 images into rows with a grey gutter."""
    h, w = rows[0][0].shape[:2]
    cols = max(len(r) for r in rows)
    out = np.full((len(rows) * (h + pad) + pad, cols * (w + pad) + pad, 3), 160, np.uint8)
    for i, row in enumerate(rows):
        for j, img in enumerate(row):
            if img.ndim == 2:
                img = np.repeat(img[:, :, None], 3, axis=2)
            y, x = pad + i * (h + pad), pad + j * (w + pad)
            out[y : y + h, x : x + w] = img
    return out


def preview(
    sources: list[str], split: str, per_source: int, size: int, seed: int, augment: bool
) -> np.ndarray:
    from training.lines.sample import make_sample

    # Spread the indices: the first kanji files are punctuation and digits.
    samples = [
        make_sample(src, split, 101 * i + 7, size, augment=augment, seed=seed)
        for src in sources
        for i in range(per_source)
    ]
    top = [s.image for s in samples]
    bottom = [colour_labels(s.labels) for s in samples]
    return grid([top, bottom])


def run_preview(args: argparse.Namespace) -> int:
    from daemon.imageio import save_png
    from training.lines.sample import SOURCES, SampleError

    sources = [s.strip() for s in args.sources.split(",") if s.strip()]
    bad = [s for s in sources if s not in SOURCES]
    if not sources or bad:
        print(
            f"dhi preview-lines: unknown or missing sources {bad or sources}: use {','.join(SOURCES)}",
            file=sys.stderr,
        )
        return 2
    if not 1 <= args.per_source <= 64:
        print("dhi preview-lines: --per-source must be between 1 and 64", file=sys.stderr)
        return 2
    try:
        img = preview(
            sources, args.split, args.per_source, args.size, args.seed, not args.no_augment
        )
    except (SampleError, ValueError) as exc:
        print(f"dhi preview-lines: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_png(out, img)
    print(out)
    return 0
