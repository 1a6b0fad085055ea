"""Vectoriser benchmark: DHI against classic centreline tools, on held-out drawings.

Every method sees the same 512² drawings (held-out test split of Hershey, KanjiVG and
doodles at pen widths 2, 4 and 8 px) and is scored by the same code (daemon/vector/metrics.py).
Baselines get the same Otsu ink mask DHI uses. F1 scores pool the counts of all drawings of a
pen width; F@1px and Chamfer are means per drawing; strokes ratio is emitted / drawn, summed.

* DHI: with the U-Net's masks when daemon/weights/seg.pt exists, otherwise with the
  classical skeleton masks (said so in the table); and with the ground-truth masks as the
  upper bound of the graph stage alone (never to be read as the model's score).
* DHI i = 0: the same, naive inference (Eq. 3.6), to show what the feedback loop adds.
* OpenCV Guo-Hall thinning + sknw; skimage skeletonize(method="lee") + sknw;
  autotrace in centreline mode; potrace (outlines: the strawman).
Then where the key vertices are missed: recall on the true key vertices that the raster
shows and on those it hides (strokes overlapping there; daemon/vector/metrics.py), and then
naive all-pairs vs pruned candidates on tiled drawings of ~50, 200 and 500 vertices.

    python benchmarks/bench_vectorise.py [--per-source 3] [--out docs/vectorise_bench.md]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from daemon.vector.graph import (  # noqa: E402
    VectorParams,
    binarise,
    default_segmenter,
    masks_from_labels,
    page_window,
    segmenter_stride,
    vectorise,
    vectorise_masks,
    working_page,
)
from daemon.vector.metrics import (  # noqa: E402
    Drawing,
    dhi_drawing,
    evaluate,
    gt_drawing,
    hidden_key_vertices,
    pooled,
)

KEYS = ("junction_f1", "vertex_f1", "edge_f1", "fscore", "chamfer", "strokes_ratio")
HEAD = ("junction F1", "vertex F1", "edge F1", "F@1px", "Chamfer px", "strokes ratio")


# ---- baselines ------------------------------------------------------------------------------


def sknw_drawing(skeleton: np.ndarray) -> Drawing:
    import sknw

    g = sknw.build_sknw(skeleton.astype(np.uint16), multi=True, ring=True)
    index = {n: k for k, n in enumerate(g.nodes)}
    verts = np.array([np.asarray(g.nodes[n]["o"], float)[::-1] for n in g.nodes]).reshape(-1, 2)
    edges, curves = [], []
    for s, e, k in g.edges(keys=True):
        pts = np.asarray(g.edges[s, e, k]["pts"], float).reshape(-1, 2)[:, ::-1]
        edges.append((index[s], index[e]))
        curves.append(np.concatenate([verts[[index[s]]], pts, verts[[index[e]]]]))
    return Drawing(verts, edges, curves, len(edges))


def guo_hall(gray: np.ndarray) -> Drawing:
    import cv2

    ink = binarise(gray).astype(np.uint8) * 255
    return sknw_drawing(cv2.ximgproc.thinning(ink, thinningType=cv2.ximgproc.THINNING_GUOHALL) > 0)


def lee(gray: np.ndarray) -> Drawing:
    from skimage.morphology import skeletonize

    return sknw_drawing(skeletonize(binarise(gray), method="lee") > 0)


def _paths_graph(polylines: list[np.ndarray], merge: float = 2.0) -> Drawing:
    """Paths -> graph: path ends within ``merge`` px are one vertex."""
    from scipy.spatial import cKDTree

    polylines = [p for p in polylines if len(p) >= 2]
    if not polylines:
        return Drawing(np.zeros((0, 2)), [], [], 0)
    ends = np.array([p[i] for p in polylines for i in (0, -1)], float)
    parent = np.arange(len(ends))

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in cKDTree(ends).query_pairs(merge):
        parent[root(a)] = root(b)
    roots = np.array([root(a) for a in range(len(ends))])
    uniq, lab = np.unique(roots, return_inverse=True)
    verts = np.array([ends[lab == k].mean(axis=0) for k in range(len(uniq))])
    edges = [(int(lab[2 * k]), int(lab[2 * k + 1])) for k in range(len(polylines))]
    return Drawing(verts, edges, polylines, len(polylines))


def _bezier(p0, p1, p2, p3, n: int = 8) -> np.ndarray:
    t = np.linspace(0, 1, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


def autotrace_centreline(gray: np.ndarray) -> Drawing:
    import autotrace

    binary = np.where(binarise(gray), 0, 255).astype(np.uint8)
    h = gray.shape[0]
    vec = autotrace.Bitmap(np.dstack([binary] * 3)).trace(
        centerline=True, background_color=(255, 255, 255)
    )
    polylines = []
    for path in vec.paths:
        pts: list[np.ndarray] = []
        for sp in path.splines:
            ctrl = np.array([(p.x - 0.5, h - p.y - 0.5) for p in sp.points], float)
            seg = _bezier(*ctrl) if len(ctrl) == 4 else ctrl[[0, -1]]
            pts.extend(seg if not pts else seg[1:])
        polylines.append(np.asarray(pts))
    return _paths_graph(polylines)


def potrace_outline(gray: np.ndarray) -> Drawing:
    import potrace

    paths = potrace.Bitmap(~binarise(gray)).trace()
    polylines = []
    for curve in paths:
        cur = np.array([curve.start_point.x, curve.start_point.y]) - 0.5
        pts = [cur]
        for seg in curve.segments:
            end = np.array([seg.end_point.x, seg.end_point.y]) - 0.5
            if seg.is_corner:
                c = np.array([seg.c.x, seg.c.y]) - 0.5
                pts += [c, end]
            else:
                c1 = np.array([seg.c1.x, seg.c1.y]) - 0.5
                c2 = np.array([seg.c2.x, seg.c2.y]) - 0.5
                pts += list(_bezier(cur, c1, c2, end)[1:])
            cur = end
        polylines.append(np.asarray(pts))
    # Outlines are closed loops: as a graph, each is a cycle with no key vertex.
    verts, edges, curves = [], [], []
    for p in polylines:
        base = len(verts)
        verts += list(p[:-1])
        edges += [(base + k, base + (k + 1) % (len(p) - 1)) for k in range(len(p) - 1)]
        curves.append(p)
    return Drawing(np.asarray(verts).reshape(-1, 2), edges, curves, len(polylines))


# ---- the run --------------------------------------------------------------------------------


def drawings(per_source: int, pens: tuple[float, ...], sources: tuple[str, ...], size: int = 512):
    from training.lines.sample import make_sample

    for pen in pens:
        for source in sources:
            for index in range(per_source):
                yield pen, make_sample(source, "test", index, size=size, pen_width=pen)


def fp32_twin(seg):  # noqa: ANN001, ANN201 - a Segmenter or None
    """The shipped net on ONNX Runtime in fp32, when the default runs in bf16 (a CPU with
    native bf16): the two rows show what the faster precision costs, in the same run."""
    if seg is None or not seg.backend.endswith("bf16"):
        return None
    from daemon.vector.segment import Segmenter

    old = os.environ.get("DHI_SEG_BACKEND")
    os.environ["DHI_SEG_BACKEND"] = "onnx"
    try:
        return Segmenter.load(seg.name)
    finally:
        if old is None:
            os.environ.pop("DHI_SEG_BACKEND")
        else:
            os.environ["DHI_SEG_BACKEND"] = old


def methods(seg, twin=None) -> dict[str, Callable]:  # noqa: ANN001 - Segmenters or None
    dhi_name = "DHI (U-Net masks)" if seg is not None else "DHI (classical masks, no weights)"
    segm = seg if seg is not None else "classical"

    def dhi(i_max: int) -> Callable:
        return lambda s: dhi_drawing(vectorise(s.image, VectorParams(i_max=i_max), segm))

    def dhi_gt(i_max: int) -> Callable:
        return lambda s: dhi_drawing(
            vectorise_masks(s.image, masks_from_labels(s.labels), VectorParams(i_max=i_max))
        )

    out = {
        dhi_name: dhi(10),
        dhi_name.replace("DHI", "DHI i=0"): dhi(0),
    }
    if twin is not None:
        out["DHI (U-Net masks, fp32 ONNX Runtime)"] = lambda s: dhi_drawing(
            vectorise(s.image, VectorParams(), twin)
        )
    out |= {
        "DHI (ground-truth masks, upper bound)": dhi_gt(10),
        "DHI i=0 (ground-truth masks)": dhi_gt(0),
        "Guo-Hall + sknw": lambda s: guo_hall(s.image),
        "skimage lee + sknw": lambda s: lee(s.image),
    }
    for name, fn, mod in (
        ("autotrace centreline", autotrace_centreline, "autotrace"),
        ("potrace (outlines)", potrace_outline, "potrace"),
    ):
        try:
            __import__(mod)
            out[name] = lambda s, fn=fn: fn(s.image)
        except ImportError:
            out[name + " (not installed)"] = None
    return out


def warm_up_windows(samples: list, nets: list) -> None:
    """Run each net once at every window size the drawings will be read at. The CPU backends
    set up their kernels once per input size (in bf16 about 45 ms more for the first pass
    at 512²), and a running daemon has done so for the sizes it keeps seeing; timed cold, the
    first method on each new size would carry it (docs/vectorise.md, step 0)."""
    for net in (n for n in nets if n is not None):
        seen: set[tuple[int, ...]] = set()
        for _, s in samples:
            gray = page_window(working_page(s.image, align=segmenter_stride(net)))[0]
            if gray.shape not in seen:
                seen.add(gray.shape)
                net.predict(gray)


def quality_table(
    per_source: int,
    pens: tuple[float, ...],
    sources: tuple[str, ...] = ("hershey", "kanjivg", "doodle"),
) -> list[str]:
    seg = default_segmenter()
    twin = fp32_twin(seg)
    ms = methods(seg, twin)
    scores: dict[tuple[str, float], list[dict]] = {}
    times: dict[tuple[str, float], list[float]] = {}
    guo_hall(np.full((16, 16), 255, np.uint8) - np.eye(16, dtype=np.uint8) * 255)  # JIT warm-up
    samples = list(drawings(per_source, pens, sources))
    warm_up_windows(samples, [seg, twin])
    from tqdm import tqdm

    for pen, s in tqdm(samples, unit="drawing", file=sys.stderr):
        gt = gt_drawing(s)
        hidden = hidden_key_vertices(gt, binarise(s.image), pen)
        for name, fn in ms.items():
            if fn is None:
                continue
            t0 = time.perf_counter()
            pred = fn(s)
            times.setdefault((name, pen), []).append(time.perf_counter() - t0)
            scores.setdefault((name, pen), []).append(evaluate(pred, gt, hidden=hidden, pen=pen))
    lines = [
        f"Held-out test split, 512², {per_source} drawings per source ({', '.join(sources)}) "
        f"per pen width ({len(sources) * per_source} per width); segmenter: "
        + (
            f"U-Net daemon/weights/seg.pt on {seg.backend}"
            if seg is not None
            else "none installed (classical masks)"
        ),
        "",
        "| pen | method | " + " | ".join(HEAD) + " | median ms |",
        "|---|---|" + "---|" * (len(HEAD) + 1),
    ]
    for pen in pens:
        for name, fn in ms.items():
            if fn is None:
                lines.append(f"| {pen:g} | {name} |" + " n/a |" * (len(HEAD) + 1))
                continue
            agg = pooled(scores[(name, pen)])
            vals = [agg[k] for k in KEYS]
            ms_med = 1000 * float(np.median(times[(name, pen)]))
            lines.append(
                f"| {pen:g} | {name} | "
                + " | ".join(f"{v:.3f}" for v in vals)
                + f" | {ms_med:.0f} |"
            )
    return lines + hidden_table(pens, ms, scores)


def hidden_table(pens: tuple[float, ...], ms: dict, scores: dict) -> list[str]:
    """Key-vertex recall on the vertices the raster shows and on those it hides."""
    lines = [
        "",
        "Where key vertices are missed: recall within 3 px on the true key vertices the raster "
        "shows, and on those it hides (strokes overlap there, so the ink's own degree differs "
        "from the graph's; daemon/vector/metrics.py `hidden_key_vertices`). And the "
        "other way round: of the predicted junctions that match no true one, those where the "
        "drawn strokes pass twice within the ink's reach (pen/2 + 3 px) with no true junction "
        "within 6 px, so the raster shows a junction the pen-path truth lacks (a stroke "
        "stopping just short of another). A diagnostic only: the scores above count every "
        "vertex.",
        "",
        "| pen | method | visible recall | hidden recall | hidden share of key vertices "
        "| false junctions | of them at touching inks |",
        "|---|---|---|---|---|---|---|",
    ]
    for pen in pens:
        for name, fn in ms.items():
            if fn is None or name.startswith(("DHI i=0", "potrace")) or "fp32" in name:
                continue
            agg = pooled(scores[(name, pen)])
            n_vis, n_hid = agg["visible_count"], agg["hidden_count"]
            share = n_hid / max(1, n_vis + n_hid)
            lines.append(
                f"| {pen:g} | {name} | {agg['visible_recall']:.3f} | "
                f"{agg['hidden_recall']:.3f} | {share:.3f} ({n_hid} of {n_vis + n_hid}) | "
                f"{agg['false_junctions']} | {agg['touching_false_junctions']} |"
            )
    return lines


def tiled(n_tiles: int, tile: int = 128, pen: float = 2.0):
    """A drawing of n_tiles x n_tiles held-out doodles and KanjiVG glyphs, with its labels."""
    from training.lines.sample import make_sample

    size = n_tiles * tile
    img = np.full((size, size), 255, np.uint8)
    lab = np.zeros((size, size), np.uint8)
    k = 0
    for r in range(n_tiles):
        for c in range(n_tiles):
            s = make_sample(("doodle", "kanjivg")[k % 2], "test", k, size=tile, pen_width=pen)
            img[r * tile : (r + 1) * tile, c * tile : (c + 1) * tile] = s.image
            lab[r * tile : (r + 1) * tile, c * tile : (c + 1) * tile] = s.labels
            k += 1
    return img, lab


def speed_table(targets=(50, 200, 500)) -> list[str]:
    lines = [
        "",
        "Naive all-pairs vs pruned candidates (ground-truth masks of tiled held-out drawings):",
        "",
        "| vertices | pairs tested naive | pairs tested pruned | naive ms | pruned ms | speed-up | same graph |",
        "|---|---|---|---|---|---|---|",
    ]
    n_tiles = 1
    for target in targets:
        while True:
            img, lab = tiled(n_tiles)
            probs = masks_from_labels(lab)
            t0 = time.perf_counter()
            pruned = vectorise_masks(img, probs, VectorParams())
            t_pruned = time.perf_counter() - t0
            if len(pruned.vertices) >= target or n_tiles >= 12:
                break
            n_tiles += 1
        t0 = time.perf_counter()
        naive = vectorise_masks(img, probs, VectorParams(naive=True))
        t_naive = time.perf_counter() - t0
        same = naive.edges == pruned.edges
        lines.append(
            f"| {len(pruned.vertices)} | {naive.candidates} | {pruned.candidates} | "
            f"{1000 * t_naive:.0f} | {1000 * t_pruned:.0f} | {t_naive / t_pruned:.1f}x | "
            f"{'yes' if same else 'NO'} |"
        )
        n_tiles += 1
    return lines


def split_header(size: int, per_source: int, seg, seconds: float) -> str:  # noqa: ANN001
    """The first line of a robustness report: which drawings, which net, how long."""
    net = f"U-Net daemon/weights/seg.pt on {seg.backend}" if seg else "classical masks"
    return (
        f"Held-out test split, {size}², {per_source} drawings per source and pen "
        f"({3 * per_source} per pen); segmenter: {net}; {seconds:.0f} s."
    )


def write_report(out: Path, title: str, script: str, argv: list[str] | None, body: list[str]):
    """Print a benchmark's Markdown report, headed by the command that made it, and save it."""
    cmd = " ".join([f"python benchmarks/{script}", *(sys.argv[1:] if argv is None else argv)])
    text = "\n".join([f"# {title}", "", f"`{cmd}`", "", *body]) + "\n"
    print(text)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--per-source", type=int, default=3, help="drawings per source and pen")
    parser.add_argument("--pens", type=float, nargs="+", default=[2.0, 4.0, 8.0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "vectorise_bench.md")
    parser.add_argument("--no-speed", action="store_true")
    parser.add_argument(
        "--sources", default="hershey,kanjivg,doodle", help="comma-separated line sources"
    )
    parser.add_argument(
        "--full", action="store_true", help="also time naive inference at 500 vertices (minutes)"
    )
    args = parser.parse_args(argv)
    lines: list[str] = []
    sources = tuple(x for x in args.sources.split(",") if x)
    bad = [x for x in sources if x not in ("hershey", "kanjivg", "doodle")]
    if bad or not sources:
        parser.error(f"--sources: unknown {bad or 'empty'}; use hershey, kanjivg, doodle")
    lines += quality_table(args.per_source, tuple(args.pens), sources)
    if not args.no_speed:
        lines += speed_table((50, 200, 500) if args.full else (50, 200))
    write_report(args.out, "Vectoriser benchmark", "bench_vectorise.py", argv, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
