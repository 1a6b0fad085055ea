"""End-to-end `vectorise` reading only the window round the ink (daemon/vector/graph.py
`reading_window`) against reading the whole page, in the same run on the same drawings.

    .venv/bin/python benchmarks/bench_reading_window.py [--per-source 8] [--threads 2]

Two kinds of page: the held-out test drawings at 512², which the corpus scales to fill the
page, and the same drawings on a 1024 x 768 canvas, as a sketch sits on an artist's canvas
(the paper round them is drawn with the drawing's own paper level and grain). Each drawing
is timed both ways, alternating which goes first; the table gives the median time, the
median of the per-drawing ratios, and how many graphs came out with the same edges and
vertices within 0.05 px.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from daemon.vector import graph  # noqa: E402
from daemon.vector.graph import VectorParams, paper_grain, vectorise  # noqa: E402
from daemon.vector.segment import load_default  # noqa: E402
from training.lines.sample import make_sample  # noqa: E402


def on_canvas(img: np.ndarray, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """``img`` placed off-centre on a larger page of its own paper level and grain."""
    level, grain = paper_grain(img)
    page = np.clip(rng.normal(level, max(grain, 0.5), shape), 0, 255).astype(np.uint8)
    y, x = (
        int(rng.integers(0, shape[0] - img.shape[0])),
        int(rng.integers(0, shape[1] - img.shape[1])),
    )
    page[y : y + img.shape[0], x : x + img.shape[1]] = img
    return page


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-source", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    net = load_default()
    if net is None:
        print("no segmentation weights installed (daemon/weights/seg.pt)", file=sys.stderr)
        return 1
    rng = np.random.default_rng(0)
    pages: dict[str, list[np.ndarray]] = {"512² test drawing": [], "on a 1024 x 768 canvas": []}
    for src in ("hershey", "kanjivg", "doodle"):
        for i in range(args.per_source):
            for pen in (2.0, 4.0, 8.0):
                img = make_sample(src, "test", i, 512, pen).image
                pages["512² test drawing"].append(img)
                pages["on a 1024 x 768 canvas"].append(on_canvas(img, (768, 1024), rng))
    prm, whole_page = VectorParams(), VectorParams(window=False)
    vectorise(pages["512² test drawing"][0], prm, net)  # warm-up: the net's first pass
    print(
        f"Reading window against whole page, {len(pages['512² test drawing'])} drawings "
        f"each, backend {net.backend}, {args.threads} threads\n"
    )
    print(
        "| page | whole page, median ms | window, median ms | window / whole (median) "
        "| window area | same graph |"
    )
    print("|---|---|---|---|---|---|")
    from tqdm import tqdm

    for kind, imgs in pages.items():
        t_whole, t_win, areas, same = [], [], [], 0
        for k, img in enumerate(tqdm(imgs, desc=kind, unit="page", file=sys.stderr)):
            order = [("window", prm), ("whole", whole_page)]
            got = {}
            for tag, params in order if k % 2 else order[::-1]:
                t0 = time.perf_counter()
                got[tag] = vectorise(img, params, net)
                (t_win if tag == "window" else t_whole).append(time.perf_counter() - t0)
            a, b = got["window"], got["whole"]
            same += int(
                a.edges == b.edges
                and a.vertices.shape == b.vertices.shape
                and bool(np.allclose(a.vertices, b.vertices, atol=0.05))
            )
            pg = graph.working_page(img, prm, align=net.stride)
            y0, y1, x0, x1 = pg.window
            areas.append((y1 - y0) * (x1 - x0) / img.size)
        ratio = np.median(np.asarray(t_win) / np.asarray(t_whole))
        print(
            f"| {kind} | {1e3 * np.median(t_whole):.1f} | {1e3 * np.median(t_win):.1f} "
            f"| {ratio:.2f}x | {np.mean(areas):.2f} | {same}/{len(imgs)} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
