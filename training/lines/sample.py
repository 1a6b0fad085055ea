"""One labelled training sample: `make_sample(source, split, index, ...)`.

The sample is a pure function of its arguments: the drawing is chosen by
(source, split, index), the pen, augmentation and photometry by those plus
`seed`. Labels are computed from the final (augmented) vector strokes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from training.lines import doodles, hershey, kanjivg
from training.lines.augment import (
    CLEAN,
    USUAL,
    HardLooks,
    apply_geometry,
    lit_and_levelled,
    random_geometry,
    random_photometry,
    shade,
)
from training.lines.labels import disc_vertices, find_graph, label_map
from training.lines.normalise import fit_inside, normalise
from training.lines.rasterise import coverage, width_profile
from training.lines.splits import check_split, stable_seed

SOURCES = ("hershey", "kanjivg", "doodle")
# Pen widths at a 256-px canvas; other canvas sizes scale them.
PEN_MIN, PEN_MAX = 1.0, 10.0


@dataclass
class LineSample:
    image: np.ndarray  # H×W uint8, dark ink on white paper
    labels: np.ndarray  # H×W uint8: 0 background, 1 edge, 2 vertex
    vertices: np.ndarray  # (N,2) float32 ground-truth vertices, x=column, y=row, pixel centres
    edges: list[tuple[int, int]]  # ground-truth graph: stroke pieces between consecutive vertices
    strokes: list[np.ndarray]  # the drawn polylines in canvas pixels, (K,2) float32
    pen_width: float
    source: str = ""
    drawing_id: str = ""
    # per vertex: "end", "corner", "cross", or "mid" (degree 2 on a loop: no disc painted)
    kinds: list[str] = field(default_factory=list)


class SampleError(ValueError):
    pass


def source_drawing(source: str, split: str, index: int) -> tuple[list[np.ndarray], str]:
    """The raw strokes (source units) and id of drawing `index` of `source`'s `split`."""
    check_split(split)
    if source == "hershey":
        return hershey.drawing(split, np.random.default_rng(stable_seed("hershey", split, index)))
    if source == "kanjivg":
        return kanjivg.drawing(split, index)
    if source == "doodle":
        return doodles.drawing(split, index)
    raise SampleError(f"unknown line source {source!r}: use one of {', '.join(SOURCES)}")


def sample_pen_width(rng: np.random.Generator, size: int) -> float:
    """Log-uniform in [1, 10] px at 256 px: thin lines are the common case in sketches."""
    return float(np.exp(rng.uniform(np.log(PEN_MIN), np.log(PEN_MAX))) * size / 256.0)


def make_sample(
    source: str,
    split: str,
    index: int,
    size: int = 256,
    pen_width: float | None = None,
    augment: bool = True,
    seed: int = 0,
    looks: HardLooks = USUAL,
) -> LineSample:
    if size < 16:
        raise SampleError(f"canvas size {size} is too small: use at least 16 px")
    if index < 0:
        raise SampleError(f"sample index {index} is negative")
    if pen_width is not None and not (0.5 <= pen_width <= size / 8):
        raise SampleError(
            f"pen width {pen_width} px is outside 0.5..{size / 8:g} for a {size}-px canvas"
        )
    raw, drawing_id = source_drawing(source, split, index)
    rng = np.random.default_rng(stable_seed("sample", source, split, index, seed))
    width = sample_pen_width(rng, size) if pen_width is None else float(pen_width)
    strokes = normalise(raw, size, width)
    if augment:
        strokes = apply_geometry(strokes, random_geometry(rng, size), size)
    strokes = fit_inside(strokes, size, width)
    widths = [width_profile(s, width, rng if augment else None) for s in strokes]
    cover = coverage(strokes, size, widths)
    photo = random_photometry(rng, looks.faint_ink) if augment else CLEAN
    image = shade(cover, photo, rng)
    if augment and looks.uneven_light > 0 and rng.random() < looks.uneven_light:
        image = lit_and_levelled(image, rng)
    vertices, edges, kinds = find_graph(strokes, width)
    labels = label_map(cover, disc_vertices(vertices, kinds), width)
    return LineSample(
        image=image,
        labels=labels,
        vertices=vertices,
        edges=edges,
        strokes=strokes,
        pen_width=width,
        source=source,
        drawing_id=drawing_id,
        kinds=kinds,
    )
