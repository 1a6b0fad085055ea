"""Scan conditions benchmark: the vectoriser on sketches scanned or photographed under uneven
light, with and without levelling the paper first (daemon/paper.py), and on light pencil
sketches (faint ink), in the same run.

The drawings are bench_vectorise.py's (held-out test split, 512², Hershey, KanjiVG and
doodles at pens 2, 4 and 8 px), scored by the same code (daemon/vector/metrics.py). Each is
read as rendered ("even"), then under a lamp (a ramp and a vignette) and under patchy light
(a smooth random field), dimming the page to 70 % and to 50 % at its darkest
(training/lines/augment.py `uneven_light`), evenly dimmed to 65 % (a photo in dim light:
levelling then brings the paper up, daemon/paper.py `PAPER_FLOOR`), and drawn again from the same strokes, paper,
grain and blur in faint ink (darkness 0.15-0.55 instead of 0.55-1, augment.py `FAINT_INK`),
so the ground truth is the same. Rows: DHI with its U-Net as it ships (levelling on), DHI
with `--no-level`, and Guo-Hall + sknw on the page as it is and on the levelled page
(levelling is no part of DHI's graph method: the classic tool gains from it too). The last
columns: how many pages a method refused (DHI: "ink covers 73 % of the image", or "the page
is blank"; scored as an empty drawing), and how often levelling set in (never on even paper).

    python benchmarks/bench_scans.py [--per-source 8] [--out docs/vectorise_scans.md]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_vectorise import drawings, guo_hall, split_header, write_report  # noqa: E402

from daemon.paper import level_paper  # noqa: E402
from daemon.vector.graph import (  # noqa: E402
    VectoriseError,
    VectorParams,
    default_segmenter,
    vectorise,
)
from daemon.vector.metrics import Drawing, dhi_drawing, evaluate, gt_drawing, pooled  # noqa: E402
from training.lines.augment import HardLooks, uneven_light  # noqa: E402

KEYS = ("junction_f1", "vertex_f1", "edge_f1", "chamfer")
HEAD = ("junction F1", "vertex F1", "edge F1", "Chamfer px")
CONDITIONS = (
    (("even", None, 0.0),)
    + tuple(
        (f"{kind} {int(round(100 * (1 - a)))} %", kind, a)
        for kind in ("lamp", "patchy")
        for a in (0.3, 0.5)
    )
    + (("dim 65 %", "dim", 0.35), ("faint ink", "faint", 0.0))
)


def run(per_source: int, pens: tuple[float, ...]) -> list[str]:
    from tqdm import tqdm

    from training.lines.sample import make_sample

    seg = default_segmenter()
    segm = seg if seg is not None else "classical"
    methods = {
        "DHI (levelled, as shipped)": lambda g: dhi_drawing(vectorise(g, VectorParams(), segm)),
        "DHI --no-level": lambda g: dhi_drawing(vectorise(g, VectorParams(level=False), segm)),
        "Guo-Hall + sknw": guo_hall,
        "Guo-Hall + sknw, levelled page": lambda g: guo_hall(level_paper(g)[0]),
    }
    samples = list(drawings(per_source, pens, ("hershey", "kanjivg", "doodle")))
    scores: dict[tuple, list[dict]] = {}
    levelled: dict[tuple, int] = {}
    refused: dict[tuple, int] = {}
    t0 = time.perf_counter()
    for k, (pen, s) in enumerate(tqdm(samples, unit="drawing", file=sys.stderr)):
        gt = gt_drawing(s)
        for c, (cond, kind, strength) in enumerate(CONDITIONS):
            # One light per drawing and condition, the same for every method.
            rng = np.random.default_rng([k, c])
            if kind == "faint":  # the same drawing, paper and grain, in faint ink
                index = k % per_source
                page = make_sample(
                    s.source, "test", index, 512, pen, looks=HardLooks(faint_ink=1.0)
                ).image
            elif kind is None:
                page = s.image
            elif kind == "dim":  # photographed in dim light: the whole page, evenly
                page = (s.image * np.float32(1.0 - strength)).astype(np.uint8)
            else:
                page = uneven_light(s.image, strength, rng, kind)
            levelled[(cond, pen)] = levelled.get((cond, pen), 0) + (level_paper(page)[1] > 0)
            for name, fn in methods.items():
                try:
                    pred = fn(page)
                except VectoriseError:  # "ink covers 73 %", "the page is blank": nothing drawn
                    pred = Drawing(np.zeros((0, 2)), [], [], 0)
                    refused[(cond, name, pen)] = refused.get((cond, name, pen), 0) + 1
                scores.setdefault((cond, name, pen), []).append(evaluate(pred, gt))
    lines = [
        split_header(512, per_source, seg, time.perf_counter() - t0),
        "",
        "| light | pen | method | " + " | ".join(HEAD) + " | refused | pages levelled |",
        "|---|---|---|" + "---|" * (len(HEAD) + 2),
    ]
    for cond, _, _ in CONDITIONS:
        for pen in pens:
            n = len(scores[(cond, next(iter(methods)), pen)])
            for name in methods:
                agg = pooled(scores[(cond, name, pen)])
                lines.append(
                    f"| {cond} | {pen:g} | {name} | "
                    + " | ".join(f"{agg[k]:.3f}" for k in KEYS)
                    + f" | {refused.get((cond, name, pen), 0)}/{n}"
                    + f" | {levelled[(cond, pen)]}/{n} |"
                )
    return lines


def figure(path: Path, index: int = 3) -> Path:
    """A held-out drawing under a lamp and under patchy light (rows): the page, the graph read
    from it as it is, the levelled page, and the graph read from that (columns)."""
    import cv2

    from daemon.imageio import save_png
    from daemon.vector.outputs import overlay_image
    from training.lines.sample import make_sample

    seg = default_segmenter()
    segm = seg if seg is not None else "classical"
    s = make_sample("kanjivg", "test", index, size=256, pen_width=3.0)
    rows = []
    for c, kind in enumerate(("lamp", "patchy")):
        page = uneven_light(s.image, 0.5, np.random.default_rng([index, c]), kind)
        flat = level_paper(page)[0]
        tiles = [cv2.cvtColor(cv2.resize(page, (512, 512)), cv2.COLOR_GRAY2RGB)]
        for img, level in ((page, False), (flat, True)):
            try:
                g = vectorise(img, VectorParams(level=level), segm)
                tiles.append(overlay_image(img, g.vertices, g.edges))
            except VectoriseError as exc:  # the unlevelled page may be refused outright
                tile = np.full((512, 512, 3), 255, np.uint8)
                cv2.putText(tile, str(exc)[:40], (8, 256), 0, 0.5, (200, 0, 0), 1, cv2.LINE_AA)
                tiles.append(tile)
            if not level:
                tiles.append(cv2.cvtColor(cv2.resize(flat, (512, 512)), cv2.COLOR_GRAY2RGB))
        for tile, text in zip(
            tiles, (f"{kind}, 50 %", "read as it is", "levelled", "read levelled"), strict=True
        ):
            cv2.putText(tile, text, (10, 30), 0, 0.9, (0, 0, 0), 2, cv2.LINE_AA)
        rows.append(np.concatenate(tiles, axis=1))
    grid = np.concatenate(rows, axis=0)
    return save_png(path, cv2.resize(grid, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--per-source", type=int, default=8, help="drawings per source and pen")
    parser.add_argument("--pens", type=float, nargs="+", default=[2.0, 4.0, 8.0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "vectorise_scans.md")
    parser.add_argument(
        "--figure", type=Path, default=ROOT / "docs" / "img" / "vector_lighting.png"
    )
    args = parser.parse_args(argv)
    print(f"figure: {figure(args.figure)}", file=sys.stderr)
    lines = run(args.per_source, tuple(args.pens))
    write_report(args.out, "Vectorising real scans", "bench_scans.py", argv, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
