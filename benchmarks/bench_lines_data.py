"""What one training drawing of the line-drawing corpus costs to make, and its rasteriser
against the full-page one it replaced (`full_page_coverage`), in the same run.

    .venv/bin/python benchmarks/bench_lines_data.py [--per-source 20] [--size 256]

The training loader makes every drawing on the fly (training/seg/data.py), so on a CPU its
cost limits the steps a second once the net's step is cheap (bf16 autocast). The first
table times `make_sample` (source, normalise, augment, rasterise, labels, paper) per
drawing; the second times the two rasterisers on the strokes of the same drawings, which
must give the same pixels (checked here too, as in the tests).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import training.lines.rasterise as raster
import training.lines.sample as sample_mod
from training.lines.augment import HardLooks
from training.lines.sample import SOURCES, make_sample


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-source", type=int, default=20)
    ap.add_argument("--size", type=int, default=256)
    args = ap.parse_args(argv)
    looks = HardLooks(0.35, 0.3)  # the shipped net's last legs' mix of faint and lit pages

    calls: list[tuple] = []
    real = sample_mod.coverage

    def recording(*a, **k):  # noqa: ANN002, ANN003, ANN202 - records make_sample's calls
        calls.append((a, k))
        return real(*a, **k)

    sample_mod.coverage = recording
    times: dict[str, list[float]] = {src: [] for src in SOURCES}
    try:
        for src in SOURCES:
            for i in range(args.per_source):
                t0 = time.perf_counter()
                make_sample(src, "train", i, args.size, looks=looks)
                times[src].append(time.perf_counter() - t0)
    finally:
        sample_mod.coverage = real

    print(f"make_sample, {args.size}², {args.per_source} training drawings per source")
    print("| source | median ms per drawing |")
    print("|---|---|")
    for src, ts in times.items():
        print(f"| {src} | {1000 * float(np.median(ts)):.1f} |")

    box = full = 0.0
    same = 0
    for a, k in calls:
        strokes, size, widths = a[0], a[1], a[2]
        t0 = time.perf_counter()
        fast = raster.coverage(strokes, size, widths, **k)
        box += time.perf_counter() - t0
        t0 = time.perf_counter()
        ref = raster.full_page_coverage(strokes, size, widths)
        full += time.perf_counter() - t0
        same += int(np.array_equal(fast, ref))
    n = max(1, len(calls))
    print(f"\nrasteriser, the same {len(calls)} drawings' strokes ({same} of them pixel-identical)")
    print("| rasteriser | mean ms per drawing | vs full page |")
    print("|---|---|---|")
    print(f"| full page (baseline) | {1000 * full / n:.1f} | 1.00x |")
    print(
        f"| per-stroke boxes (`coverage`) | {1000 * box / n:.1f} | {box / max(full, 1e-12):.2f}x |"
    )
    return 0 if same == len(calls) else 1


if __name__ == "__main__":
    raise SystemExit(main())
