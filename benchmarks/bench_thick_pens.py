"""Thick pens benchmark: the vectoriser on pages drawn with a pen thicker than any it was
trained on (a marker scanned at 300 dpi), read scaled down to an 8-px pen (as shipped) and
read as they are, in the same run, with Guo-Hall + sknw on the same pages.

Held-out test drawings (Hershey, KanjiVG, doodles) at 1024² with pens of 8 (a control: below
`PEN_MAX`, never scaled), 16 and 24 px, scored by daemon/vector/metrics.py at 3 px in the
page's own pixels. The net was trained at 256² on pens of 1-10 px.

    python benchmarks/bench_thick_pens.py [--per-source 4] [--out docs/vectorise_thick_pens.md]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_vectorise import drawings, guo_hall, split_header, write_report  # noqa: E402

from daemon.vector.graph import VectorParams, default_segmenter, vectorise  # noqa: E402
from daemon.vector.metrics import dhi_drawing, evaluate, gt_drawing, pooled  # noqa: E402

KEYS = ("junction_f1", "vertex_f1", "edge_f1", "chamfer", "strokes_ratio")
HEAD = ("junction F1", "vertex F1", "edge F1", "Chamfer px", "strokes ratio")


def run(per_source: int, pens: tuple[float, ...], size: int) -> list[str]:
    from tqdm import tqdm

    seg = default_segmenter()
    segm = seg if seg is not None else "classical"
    scales: dict[float, list[float]] = {}

    def shipped(s):  # noqa: ANN001, ANN202 - a LineSample
        g = vectorise(s.image, VectorParams(), segm)
        scales.setdefault(s.pen_width, []).append(g.scale)
        return dhi_drawing(g)

    methods = {
        "DHI (thick pens scaled, as shipped)": shipped,
        "DHI, read as it is": lambda s: dhi_drawing(
            vectorise(s.image, VectorParams(rescale=False), segm)
        ),
        "Guo-Hall + sknw": lambda s: guo_hall(s.image),
    }
    scores: dict[tuple[str, float], list[dict]] = {}
    t0 = time.perf_counter()
    samples = list(drawings(per_source, pens, ("hershey", "kanjivg", "doodle"), size=size))
    for pen, s in tqdm(samples, unit="drawing", file=sys.stderr):
        gt = gt_drawing(s)
        for name, fn in methods.items():
            scores.setdefault((name, pen), []).append(evaluate(fn(s), gt))
    lines = [
        split_header(size, per_source, seg, time.perf_counter() - t0),
        "",
        "| pen | method | " + " | ".join(HEAD) + " | read at scale |",
        "|---|---|" + "---|" * (len(HEAD) + 1),
    ]
    for pen in pens:
        for name in methods:
            agg = pooled(scores[(name, pen)])
            sc = scales.get(pen, [1.0]) if name.startswith("DHI (") else [1.0]
            lines.append(
                f"| {pen:g} | {name} | "
                + " | ".join(f"{agg[k]:.3f}" for k in KEYS)
                + f" | {min(sc):.2f}–{max(sc):.2f} |"
            )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--per-source", type=int, default=4, help="drawings per source and pen")
    parser.add_argument("--pens", type=float, nargs="+", default=[8.0, 16.0, 24.0])
    parser.add_argument("--size", type=int, default=1024)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "vectorise_thick_pens.md")
    args = parser.parse_args(argv)
    lines = run(args.per_source, tuple(args.pens), args.size)
    write_report(args.out, "Vectorising thick pens", "bench_thick_pens.py", argv, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
