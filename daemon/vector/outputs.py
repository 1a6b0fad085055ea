"""What the vectoriser writes: the JSON graph, SVG, a review overlay and the masks.

JSON: ``{"width", "height", "vertices": [[x, y]], "edges": [[i, j]], "strokes": [[[x, y]]]}``
in input pixels, x = column, y = row, the centre of pixel (0, 0) at (0, 0). SVG's user units
put pixel (0, 0)'s centre at (0.5, 0.5), so the SVG adds half a pixel: it then lies exactly
over the input image in any viewer.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from daemon.imageio import save_png


def simplify(stroke: np.ndarray, tolerance: float) -> np.ndarray:
    """Douglas-Peucker to ``tolerance`` px; ends (and closed loops) are kept."""
    pts = np.asarray(stroke, np.float32).reshape(-1, 2)
    if tolerance <= 0 or len(pts) < 3:
        return pts
    closed = bool(np.allclose(pts[0], pts[-1]))
    body = pts[:-1] if closed else pts
    out = cv2.approxPolyDP(body.reshape(-1, 1, 2), tolerance, closed).reshape(-1, 2)
    return np.concatenate([out, out[:1]]) if closed else out


def bezier_path(stroke: np.ndarray, offset: float = 0.5) -> str:
    """An SVG path through the stroke's points, smoothed as a Catmull-Rom spline.

    Each span p1 -> p2 becomes the cubic with control points p1 + (p2 - p0) / 6 and
    p2 - (p3 - p1) / 6: it passes through every vertex, so it stays on the ink.
    """
    p = np.asarray(stroke, np.float64).reshape(-1, 2) + offset
    if len(p) < 3:
        return polyline_path(stroke, offset)
    closed = bool(np.allclose(p[0], p[-1]))
    ext = np.concatenate([[p[-2]], p, [p[1]]]) if closed else np.concatenate([[p[0]], p, [p[-1]]])
    parts = [f"M{p[0, 0]:.2f} {p[0, 1]:.2f}"]
    for k in range(1, len(ext) - 2):
        p0, p1, p2, p3 = ext[k - 1], ext[k], ext[k + 1], ext[k + 2]
        c1, c2 = p1 + (p2 - p0) / 6, p2 - (p3 - p1) / 6
        parts.append(f"C{c1[0]:.2f} {c1[1]:.2f} {c2[0]:.2f} {c2[1]:.2f} {p2[0]:.2f} {p2[1]:.2f}")
    return "".join(parts)


def polyline_path(stroke: np.ndarray, offset: float = 0.5) -> str:
    p = np.asarray(stroke, np.float64).reshape(-1, 2) + offset
    return "M" + "L".join(f"{x:.2f} {y:.2f}" for x, y in p)


def to_svg(
    width: int, height: int, strokes: list[np.ndarray], pen_width: float, bezier: bool = False
) -> str:
    """One ``<path>`` per stroke (a pen-down path, as the plotters and the seed's arm want)."""
    make = bezier_path if bezier else polyline_path
    paths = "\n".join(f'  <path d="{make(s)}"/>' for s in strokes if len(s) >= 2)
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
        f'viewBox="0 0 {width} {height}">\n'
        f'<g fill="none" stroke="#000" stroke-width="{max(pen_width, 0.5):.2f}" '
        'stroke-linecap="round" stroke-linejoin="round">\n'
        f"{paths}\n</g>\n</svg>\n"
    )


def write_json(path: str | Path, graph_json: dict[str, Any]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(graph_json, separators=(",", ":")) + "\n")
    return path


def write_svg(path: str | Path, graph: Any, bezier: bool = False) -> Path:  # a VectorGraph
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(to_svg(graph.width, graph.height, graph.strokes, graph.pen_width, bezier))
    return path


def masks_image(masks: np.ndarray) -> np.ndarray:
    """(3, H, W) probabilities -> H x W x 3 uint8: red = vertex, green = edge, blue = background."""
    m = np.clip(np.asarray(masks, np.float32), 0, 1)
    return (np.stack([m[2], m[1], m[0]], axis=2) * 255 + 0.5).astype(np.uint8)


def overlay_image(
    gray: np.ndarray, vertices: np.ndarray, edges: list[tuple[int, int]]
) -> np.ndarray:
    """The drawing faded, the edges in red and the vertices in blue, at 2x for legibility."""
    scale = 2
    base = (255 - (255 - gray.astype(np.float32)) * 0.35).astype(np.uint8)
    img = cv2.cvtColor(cv2.resize(base, None, fx=scale, fy=scale), cv2.COLOR_GRAY2RGB)
    shift = 4

    def px(p: np.ndarray) -> tuple[int, int]:
        # Pixel centre (x, y) maps to ((x + 0.5) * scale - 0.5) in the upscaled image.
        return (
            int(round(((p[0] + 0.5) * scale - 0.5) * (1 << shift))),
            int(round(((p[1] + 0.5) * scale - 0.5) * (1 << shift))),
        )

    for a, b in edges:
        cv2.line(img, px(vertices[a]), px(vertices[b]), (220, 30, 30), 2, cv2.LINE_AA, shift)
    degree = (
        np.bincount(np.asarray(edges, np.int64).ravel(), minlength=len(vertices))
        if edges
        else np.zeros(len(vertices), int)
    )
    for v, d in zip(vertices, degree, strict=True):
        colour = (30, 60, 230) if d != 2 else (150, 60, 200)
        cv2.circle(img, px(v), (3 if d != 2 else 2) << shift, colour, -1, cv2.LINE_AA, shift)
    return img


def write_overlay(path: str | Path, gray: np.ndarray, graph: Any) -> Path:
    return save_png(path, overlay_image(gray, graph.vertices, graph.edges))


def write_masks(path: str | Path, masks: np.ndarray) -> Path:
    return save_png(path, masks_image(masks))


# ---- Fig. 3.9: the feedback loop at work ----------------------------------------------------


def feedback_figure(path: Path, count: int = 6, size: int = 256, masks: str = "auto"):
    """Rows: input, naive (i = 0), i = 5, i = 10 reconstructions of held-out drawings.

    Masks come from the U-Net when its weights are installed (``masks="auto"``), else from
    the ground truth with simulated segmenter misses (discs where the edge response drops
    to 0.2), or from the clean ground truth (``masks="gt"``); the title says which.
    Returns (path, which masks).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from daemon.vector.edges import render_graph
    from daemon.vector.graph import (
        VectorParams,
        default_segmenter,
        masks_from_labels,
        vectorise_masks,
    )
    from training.lines.sample import SOURCES, make_sample

    seg = default_segmenter() if masks == "auto" else None
    if seg is not None:
        used = "U-Net (seg)"
    elif masks == "gt":
        used = "ground truth"
    else:
        used = "ground truth with simulated edge dropout"
    threshold = getattr(seg, "vertex_threshold", None)  # the net's own, as `vectorise` reads it
    rng = np.random.default_rng(0)
    fig, axes = plt.subplots(4, count, figsize=(1.7 * count, 7.0), squeeze=False)
    for c in range(count):
        s = make_sample(SOURCES[c % 3], "test", c // 3, size=size, pen_width=size / 96)
        probs = seg.predict(s.image) if seg is not None else masks_from_labels(s.labels)
        if seg is None and masks != "gt":
            probs = _drop_edges(probs, rng)
        g = vectorise_masks(s.image, probs, VectorParams(i_max=10, vertex_threshold=threshold))
        rows = [s.image]
        for i in (0, 5, 10):
            drawn = render_graph(
                g.vertices, g.history[min(i, len(g.history) - 1)], s.image.shape, g.pen_width
            )
            rows.append((255 - 255 * drawn).astype(np.uint8))
        for r, img in enumerate(rows):
            ax = axes[r][c]
            ax.imshow(img, cmap="gray", vmin=0, vmax=255)
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(("input", "i = 0 (naive)", "i = 5", "i = 10")[r])
    fig.suptitle(f"Feedback loop (Eqs 3.8-3.9), masks from {used}")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path, used


def _drop_edges(probs: np.ndarray, rng: np.random.Generator, spots: int = 12) -> np.ndarray:
    """Simulated segmenter misses: the edge response falls to 0.2 in a few discs on the ink."""
    out = probs.copy()
    rows, cols = np.nonzero(out[1] > 0.5)
    if len(rows) == 0:
        return out
    hole = np.zeros(out.shape[1:], np.uint8)
    for k in rng.choice(len(rows), size=min(spots, len(rows)), replace=False):
        cv2.circle(hole, (int(cols[k]), int(rows[k])), 7, 1, -1)
    weak = (hole > 0) & (out[1] > 0.5)
    out[1][weak], out[0][weak] = 0.2, 0.8
    return out
