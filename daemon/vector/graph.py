"""The vectoriser pipeline (thesis §3.3.2): image -> masks -> vertices -> edges -> strokes.

``vectorise`` takes a decoded image (H x W x {1,3,4} uint8 or H x W), checks that it is a
plausible line drawing, segments it (the U-Net of ``daemon.vector.segment`` when its weights
are present, otherwise a classical skeleton labelling, and the result says which), places the
vertices (Eq. 3.4) and the degree-2 chain vertices along curves, infers the edges with the
feedback loop (Eqs 3.5-3.9) and covers them with the fewest strokes (Euler trails, shared with
the plotter). ``vectorise_masks`` starts from given masks, e.g. the one-hot ground truth.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from skimage.morphology import skeletonize

from daemon.paper import level_paper, uneven_paper_warning
from daemon.plot.strokes import graph_to_strokes
from daemon.vector.edges import (
    EdgeParams,
    drop_spurs,
    infer_edges,
    join_close_ends,
    join_hidden_junctions,
    move_forks_back,
    split_corner_stubs,
)
from daemon.vector.vertices import chain_vertices, fill_pinholes, find_vertices, island_radii

MIN_SIDE = 8
MAX_PIXELS = 4096 * 4096
# The U-Net was trained on pens of 1-10 px (ink 2·area/outline up to 14 px); a thicker pen (a
# marker scanned at 300 dpi) is read from the page scaled down to an 8-px pen: on held-out
# 1024² drawings, vertex F1 0.50 -> 0.60 at a 16-px pen, 0.21 -> 0.57 at 24 px
# (benchmarks/bench_thick_pens.py).
PEN_MAX = 12.0
PEN_MASK_RATIO = 1.25  # the masks' pen estimate replaces the ink's when this much wider
PEN_MASK_HOLES = 64.0  # px²: holes filled before it (up to a square 8 px wide: speckle, not loops)
PEN_WORKING = 8.0
# How far past a junction merged inks may carry the trace's fork, in pen widths (+4 px):
# chosen on the validation split (docs/vectorise.md, "Session 12").
FORK_GAP_PENS = 12.0  # an island the line runs straight through, to a fork along its chain
FORK_SHIFT_PENS = 6.0  # a fork with no island, moved back to where its branches meet
Progress = Callable[[float, str], None]


class VectoriseError(ValueError):
    """The input cannot be vectorised; the message says why and what to do."""


@dataclass
class VectorParams:
    beta: float = 1.8  # rectangle width β of Eq. 3.5, px
    tau: float = 0.35  # initial threshold τ (Eq. 3.6)
    lam: float = 0.05  # threshold step λ (Eq. 3.9)
    i_max: int = 10  # feedback iterations; 0 is naive inference
    naive: bool = False  # test all vertex pairs (the seed's O(n²) baseline)
    tolerance: float = 0.0  # stroke simplification tolerance, px (0: keep every vertex)
    curve_tolerance: float = 0.5  # how far a chain may stray from the traced curve, px
    pen_width: float | None = None  # None: estimate from the ink
    vertex_threshold: float | None = None  # None: the segmenter's own (VERTEX_THRESHOLD)
    edge_threshold: float = 0.5
    level: bool = True  # divide out uneven paper lighting first (daemon/paper.py)
    rescale: bool = True  # read a page drawn with a pen over PEN_MAX px scaled down
    window: bool = True  # read only a window round the ink (False: the whole page)

    def edge_params(self) -> EdgeParams:
        return EdgeParams(
            beta=self.beta, tau=self.tau, lam=self.lam, i_max=self.i_max, naive=self.naive
        )


@dataclass
class VectorGraph:
    width: int
    height: int
    vertices: np.ndarray  # (N, 2) float32 (x, y), pixel-centre convention
    edges: list[tuple[int, int]]
    strokes: list[np.ndarray]
    pen_width: float
    segmenter: str  # "seg" (the U-Net), "classical", or "given" (masks passed in)
    masks: np.ndarray  # (3, H, W) float32: background, edge, vertex probabilities
    ink: np.ndarray  # H x W bool: the binarised input I
    history: list[list[tuple[int, int]]] = field(default_factory=list)
    iterations: int = 0
    candidates: int = 0
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    scale: float = 1.0  # the page was read at this fraction of its size (a thick pen)

    def to_json(self) -> dict[str, Any]:
        """The documented JSON schema (docs/vectorise.md), nothing more."""
        return {
            "width": self.width,
            "height": self.height,
            "vertices": [[round(float(x), 3), round(float(y), 3)] for x, y in self.vertices],
            "edges": [[int(a), int(b)] for a, b in self.edges],
            "strokes": [
                [[round(float(x), 3), round(float(y), 3)] for x, y in s] for s in self.strokes
            ],
        }


# ---- input checks ---------------------------------------------------------------------------


def to_gray(arr: np.ndarray, invert: bool = False) -> np.ndarray:
    """H x W uint8 with dark ink on white paper (alpha composited on white)."""
    from daemon.imageio import to_gray_on_white

    a = np.asarray(arr)
    if a.dtype != np.uint8:
        raise VectoriseError(f"the image must be 8-bit (uint8), got {a.dtype}")
    if a.ndim == 3 and a.shape[2] not in (1, 3, 4):
        raise VectoriseError(f"the image must have 1, 3 or 4 channels, got {a.shape[2]}")
    if a.ndim not in (2, 3):
        raise VectoriseError(f"the image must be H x W or H x W x C, got shape {a.shape}")
    gray = to_gray_on_white(a)
    return 255 - gray if invert else gray


PAPER_NOISE_SIGMAS = 5.0  # ink is this many grain deviations darker than the paper at least
# The masks count only on or next to ink (``gate_masks``): a looser ink, this many grain
# deviations below the paper (faint strokes the binarisation breaks keep their gaps' pixels),
# grown by INK_GATE_GROW px (the anti-aliased rim).
INK_GATE_SIGMAS = 4.0
INK_GATE_GROW = 1
VERTEX_THRESHOLD = 0.5  # p_vertex islands, unless the segmenter's card calibrates its own
PAPER_MIN_CONTRAST = 16  # grey levels: the threshold's least distance below the paper
PAPER_MAX_GRAIN = 24  # grey levels: a wider spread is no paper but a photo or a fill


def _weighted_median(values: np.ndarray, counts: np.ndarray) -> float:
    """np.median of the array holding each ``values[i]`` ``counts[i]`` times (the mean of the
    two middle elements when their number is even)."""
    order = np.argsort(values, kind="stable")
    v, c = values[order], np.cumsum(counts[order])
    n = int(c[-1])
    lo, hi = np.searchsorted(c, [(n - 1) // 2, n // 2], side="right")
    return float((v[lo] + v[hi]) / 2)


def paper_grain(gray: np.ndarray) -> tuple[float, float]:
    """The paper's grey level (the median: ink covers far less than half a line drawing) and
    its grain (1.4826 x the median absolute deviation), from the 256-bin histogram: sorting
    the pixels cost 7 ms at 512²."""
    counts = np.bincount(gray.ravel(), minlength=256)
    levels = np.arange(256, dtype=np.float64)
    paper = _weighted_median(levels, counts)
    return paper, 1.4826 * _weighted_median(np.abs(levels - paper), counts)


def binarise(gray: np.ndarray, paper: tuple[float, float] | None = None) -> np.ndarray:
    """I: ink pixels (True), by Otsu's threshold between ink and paper, kept clear of the
    paper's own grain. With sparse ink on textured paper Otsu splits the paper's histogram
    instead (in 4 % of the validation drawings it took 40 % of the page for ink), so the
    threshold never rises above the paper level (the median: ink covers far less than half a
    line drawing) minus 5 robust deviations of the grain (1.4826 x its median absolute
    deviation). A page with no such paper keeps Otsu's threshold, so that the ink fraction
    still gives it away: a photo (too wide a spread for paper) or a page mostly inked (its
    median lies on the ink's side of Otsu's threshold). ``paper``: `paper_grain(gray)`, when
    the caller has it."""
    t, _ = cv2.threshold(gray, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    paper, grain = paper or paper_grain(gray)
    if grain <= PAPER_MAX_GRAIN and paper > t:
        t = min(t, paper - max(PAPER_NOISE_SIGMAS * grain, PAPER_MIN_CONTRAST))
    return gray <= min(t, 250)


def near_ink(gray: np.ndarray, ink: np.ndarray, paper: tuple[float, float]) -> np.ndarray:
    """The ink, and the pixels a little darker than the paper next to it (INK_GATE_SIGMAS)."""
    level, grain = paper
    return ink | (gray <= level - max(INK_GATE_SIGMAS * grain, PAPER_MIN_CONTRAST / 2))


def gate_masks(
    probs: np.ndarray,
    gray: np.ndarray,
    ink: np.ndarray,
    paper: tuple[float, float] | None = None,
) -> np.ndarray:
    """The masks with edge and vertex evidence kept only on or next to ink.

    Without ink there is no line, whatever a net says: on a levelled page's grainy paper a
    net that was trained on faint ink can call much of the page edge (at a 2-px pen, a third of
    one validation page), and every speck of it became a stroke. The looser ink (see
    INK_GATE_SIGMAS) keeps a faint stroke whole where the binarised one breaks it.
    ``paper``: the page's (level, grain) when ``gray`` is only a window of it."""
    near = near_ink(gray, ink, paper or paper_grain(gray))
    size = 2 * INK_GATE_GROW + 1
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
    keep = cv2.dilate(near.view(np.uint8), disc).astype(np.float32)
    out = np.empty(probs.shape, np.float32)
    out[0] = probs[0]
    np.multiply(probs[1:], keep, out=out[1:])  # 10x faster than boolean-mask assignment
    return out


def check_drawing(gray: np.ndarray, ink: np.ndarray | None = None) -> list[str]:
    """Raise VectoriseError for what cannot be a line drawing; return warnings otherwise."""
    h, w = gray.shape
    if min(h, w) < MIN_SIDE:
        raise VectoriseError(
            f"the image is {w}x{h} px; vectorising needs at least {MIN_SIDE}x{MIN_SIDE} px"
        )
    if h * w > MAX_PIXELS:
        raise VectoriseError(
            f"the image is {w}x{h} px, above the vectoriser's limit of {MAX_PIXELS} pixels "
            f"(4096x4096); scale it down first"
        )
    lo, hi = int(gray.min()), int(gray.max())
    if hi - lo < 32:
        if hi < 128:
            raise VectoriseError(
                "the image is all dark with no paper showing; if it is light ink on a dark "
                "page, pass --invert (daemon: invert=true)"
            )
        raise VectoriseError("the page is blank: there is no ink darker than the paper")
    ink = binarise(gray) if ink is None else ink
    fraction = float(ink.mean())
    if fraction > 0.6:
        raise VectoriseError(
            f"ink covers {fraction:.0%} of the image, so the paper is probably dark; "
            "if it is light ink on a dark page, pass --invert (daemon: invert=true)"
        )
    warnings = []
    if fraction > 0.3:
        warnings.append(
            f"ink covers {fraction:.0%} of the image: this looks like a photo or filled "
            "artwork rather than a line drawing, so the graph will be poor"
        )
    return warnings


def estimate_pen_width(ink: np.ndarray) -> float:
    """The ink's stroke width in px: twice its area over its outline's length.

    A stroke of length L and width w has area L·w and an outline of about 2·L (both sides;
    the ends and the holes of loops count too, and nearly cancel).
    """
    u8 = np.ascontiguousarray(ink, dtype=np.uint8)
    contours, _ = cv2.findContours(u8, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    perimeter = sum(cv2.arcLength(c, True) for c in contours)
    if perimeter <= 0:
        return 1.0
    return float(max(1.0, 2.0 * float(u8.sum()) / perimeter))


# ---- masks ----------------------------------------------------------------------------------


def masks_from_labels(labels: np.ndarray) -> np.ndarray:
    """One-hot (3, H, W) float32 of a label image (0 background, 1 edge, 2 vertex)."""
    lab = np.asarray(labels)
    return np.stack([(lab == k).astype(np.float32) for k in range(3)])


def classical_masks(ink: np.ndarray, pen_width: float) -> np.ndarray:
    """Masks without a network: vertex discs at the skeleton's ends and junctions.

    The fallback when the segmentation weights are missing; it inherits the skeleton's
    spurs and split junctions, which is what the U-Net is there to avoid.
    """
    s = skeletonize(ink).astype(np.uint8)
    neighbours = cv2.filter2D(s, -1, np.ones((3, 3), np.float32), borderType=cv2.BORDER_CONSTANT)
    neighbours = neighbours.astype(np.int32) - s
    key = (s > 0) & ((neighbours == 1) | (neighbours >= 3))
    radius = max(2, int(round(pen_width / 2 + 1)))
    vertex = cv2.dilate(
        key.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1,) * 2)
    ).astype(bool) & cv2.dilate(ink.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    edge = ink & ~vertex
    return np.stack([~(edge | vertex), edge, vertex]).astype(np.float32)


def _segment(
    gray: np.ndarray, ink: np.ndarray, pen_width: float, segmenter: Any
) -> tuple[np.ndarray, str, float]:
    """Masks, the segmenter's name and the vertex threshold calibrated for its masks
    (``segmenter``: None or "classical", or an object with ``predict``; `vectorise` has
    resolved "auto")."""
    if segmenter is None or segmenter == "classical":
        return classical_masks(ink, pen_width), "classical", VERTEX_THRESHOLD
    probs = np.asarray(segmenter.predict(gray), dtype=np.float32)
    if probs.shape != (3, *gray.shape):
        raise RuntimeError(f"segmenter returned shape {probs.shape}, expected {(3, *gray.shape)}")
    threshold = getattr(segmenter, "vertex_threshold", None)
    name = getattr(segmenter, "name", "seg")
    return probs, name, VERTEX_THRESHOLD if threshold is None else float(threshold)


_DEFAULT: list[Any] = []


def default_segmenter() -> Any:
    """The shipped U-Net (loaded once), or None when its weights are absent or unreadable."""
    if not _DEFAULT:
        try:
            from daemon.vector.segment import load_default
        except ImportError:
            _DEFAULT.append(None)
        else:
            _DEFAULT.append(load_default())
    return _DEFAULT[0]


# ---- the pipeline ---------------------------------------------------------------------------


def _noop(fraction: float, stage: str) -> None:
    pass


def vectorise_masks(
    gray: np.ndarray,
    probs: np.ndarray,
    params: VectorParams | None = None,
    progress: Progress | None = None,
    segmenter_name: str = "given",
    ink: np.ndarray | None = None,
    warnings: list[str] | None = None,
    paper: tuple[float, float] | None = None,
) -> VectorGraph:
    """Masks (3, H, W) -> graph -> strokes, for a grey drawing (dark ink on white); ``paper``
    is the page's (level, grain) (`paper_grain`) when ``gray`` is a window of the page."""
    prm = params or VectorParams()
    say = progress or _noop
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    ink = binarise(gray) if ink is None else ink
    p_edge, p_vertex = gate_masks(probs, gray, ink, paper)[1:]
    if prm.pen_width:
        pen = prm.pen_width
    else:
        pen = estimate_pen_width(ink)
        # Faint ink at a thick pen binarises as speckle, whose outline is long: the ink alone
        # then reads a pen of 1-2 px for an 8-px stroke, and every pen-scaled rule with it.
        # The segmenter's masks over the ink, pinholes filled, keep the band's true outline;
        # they are taken only when they read a clearly wider pen (session 14: on even paper
        # the two agree, and the graphs are unchanged).
        masked = estimate_pen_width(
            fill_pinholes(ink | (p_edge > 0.5) | (p_vertex > 0.5), PEN_MASK_HOLES)
        )
        if masked > PEN_MASK_RATIO * pen:
            pen = masked

    say(0.3, "vertices")
    # The label convention (training.lines.labels): vertex discs of radius pen/2 + 2.
    vt = VERTEX_THRESHOLD if prm.vertex_threshold is None else prm.vertex_threshold
    verts = find_vertices(p_vertex, vt, expected_radius=pen / 2 + 2)
    chain = chain_vertices(
        p_edge, verts, prm.curve_tolerance, prm.edge_threshold, pen_width=pen, ink=ink
    )
    points = np.concatenate([verts.points, chain.points]).astype(np.float32)
    radii = np.concatenate([island_radii(verts), np.zeros(len(chain.points))])
    timings["vertices"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    say(0.4, f"edges 0/{prm.i_max}")

    def edge_progress(i: int, n: int) -> None:
        say(0.4 + 0.5 * i / max(n, 1), f"edges {i}/{n}")

    er = infer_edges(
        p_edge,
        p_vertex,
        points,
        radii,
        ink,
        pen,
        prm.edge_params(),
        edge_progress,
        n_islands=len(verts),
        chain_links=chain.links,
    )
    # A bulge of ink shorter than a pen width where strokes meet is no stroke end.
    er.edges = drop_spurs(points, er.edges, pen)
    # Strokes whose inks run together past a junction fork late: give the junction back.
    er.edges = join_hidden_junctions(points, er.edges, len(verts), FORK_GAP_PENS * pen + 4)
    points, er.edges = move_forks_back(
        points, er.edges, len(verts), pen, FORK_SHIFT_PENS * pen + 4, ink=ink
    )
    # A stroke that runs on past a corner island is a junction and a stroke end.
    points, er.edges = split_corner_stubs(points, er.edges, len(verts), ink, pen)
    # Stroke ends whose inks (nearly) touch are one vertex, as the labels count them (within
    # a pen and 2 px); a free trace end stops about pen/2 short of its ink's end.
    er.edges = join_close_ends(points, er.edges, 2.0 * pen + 2.0)
    timings["edges"] = time.perf_counter() - t1
    # Chain vertices that no edge kept are not part of the drawing (islands stay: dots).
    used = np.zeros(len(points), bool)
    used[: len(verts)] = True
    for a, b in er.edges:
        used[a] = used[b] = True
    if not used.all():
        new_index = np.cumsum(used) - 1
        points = points[used]
        er.edges = [(int(new_index[a]), int(new_index[b])) for a, b in er.edges]
        er.history = [
            [(int(new_index[a]), int(new_index[b])) for a, b in h if used[a] and used[b]]
            for h in er.history
        ]

    t2 = time.perf_counter()
    say(0.95, "strokes")
    strokes = graph_to_strokes(points, er.edges) if er.edges else []
    if prm.tolerance > 0:
        from daemon.vector.outputs import simplify

        strokes = [simplify(s, prm.tolerance) for s in strokes]
    timings["strokes"] = time.perf_counter() - t2
    h, w = gray.shape
    return VectorGraph(
        width=w,
        height=h,
        vertices=points,
        edges=er.edges,
        strokes=[np.asarray(s, np.float32) for s in strokes],
        pen_width=pen,
        segmenter=segmenter_name,
        masks=probs,
        ink=ink,
        history=er.history,
        iterations=er.iterations,
        candidates=er.candidates,
        warnings=list(warnings or []),
        timings=timings,
    )


def _to_page(g: VectorGraph, shape: tuple[int, int], ink: np.ndarray) -> VectorGraph:
    """A graph read from the page scaled down, in the page's own pixels (pixel centres map
    to pixel centres), with its masks at the page's size."""
    h, w = shape
    sx, sy = w / g.width, h / g.height

    def up(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, np.float32).reshape(-1, 2)
        return np.stack([(p[:, 0] + 0.5) * sx - 0.5, (p[:, 1] + 0.5) * sy - 0.5], axis=1)

    masks = np.stack([cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR) for m in g.masks])
    g.scale = float(min(1 / sx, 1 / sy))
    g.vertices, g.strokes = up(g.vertices), [up(s) for s in g.strokes]
    g.masks, g.ink, g.width, g.height = masks, ink, w, h
    g.pen_width = g.pen_width * (sx + sy) / 2
    return g


def drawing_gray(
    image: np.ndarray, invert: bool = False, level: bool = True
) -> tuple[np.ndarray, float]:
    """The grey page the vectoriser reads, and how uneven its paper was (0: even, or not
    levelled). An image of a size it refuses raises here, before any pixel work."""
    gray = to_gray(image, invert)
    h, w = gray.shape
    if min(h, w) < MIN_SIDE or h * w > MAX_PIXELS:
        check_drawing(gray)  # raises with the size message
    # A lamp's fall-off would pass for ink under one global threshold: divide it out first.
    return level_paper(gray) if level else (gray, 0.0)


@dataclass
class WorkingPage:
    """What the vectoriser reads from an image: the grey page (levelled), its ink, pen and
    warnings, and the copy the net segments: the page itself, or for a pen thicker than
    PEN_MAX the page scaled down to a PEN_WORKING pen (``scale`` < 1). Of that copy, only
    ``window`` (y0, y1, x0, x1; `reading_window`) is segmented and read."""

    gray: np.ndarray
    ink: np.ndarray
    pen: float
    warnings: list[str]
    scale: float
    work: np.ndarray
    work_ink: np.ndarray
    work_pen: float
    window: tuple[int, int, int, int]
    paper: tuple[float, float]  # the working copy's paper level and grain (`paper_grain`)


# Paper kept round the ink in the window the net reads: with the window on the net's own grid
# (`reading_window`), 32 px change its probabilities on the ink by at most 0.017 (54 validation
# drawings; bf16 against fp32 differ by up to 0.046). 16 px changed them by up to 0.09.
READ_MARGIN = 32
READ_MIN_PIECE = 8  # px: a smaller piece of near-ink is a speck of the paper's grain
READ_SIDE_STEP = 64  # px: window sides come in whole steps, so the backends' kernels are reused


def reading_window(
    gray: np.ndarray, ink: np.ndarray, paper: tuple[float, float], align: int | None = 1
) -> tuple[int, int, int, int]:
    """The part of the page worth reading, as (y0, y1, x0, x1): the ink and the near-ink the
    ink gate keeps (`gate_masks`), but for specks of grain, with READ_MARGIN px of paper round.

    A sketch seldom fills its canvas, and the net and the graph stage cost in proportion to
    the pixels they read. Nothing outside the window becomes a vertex or an edge. Its
    corner lies on multiples of ``align`` (the net's stride): the net then sees the ink at the
    same phase of its downsampling as on the whole page, and gives nearly the same numbers.
    ``align`` None (a segmenter whose grid is unknown): the whole page."""
    h, w = gray.shape
    if align is None:
        return 0, h, 0, w
    # Specks of grain a little darker than the paper pass the gate too, all over the page:
    # only pieces of READ_MIN_PIECE px or more count as drawing.
    near = near_ink(gray, ink, paper).view(np.uint8)
    _, _, stats, _ = cv2.connectedComponentsWithStats(near, connectivity=8)
    boxes = stats[1:][stats[1:, cv2.CC_STAT_AREA] >= READ_MIN_PIECE]
    if len(boxes) == 0:
        return 0, h, 0, w
    grow = INK_GATE_GROW + READ_MARGIN
    y0 = max(0, int(boxes[:, cv2.CC_STAT_TOP].min()) - grow)
    x0 = max(0, int(boxes[:, cv2.CC_STAT_LEFT].min()) - grow)
    y1 = int((boxes[:, cv2.CC_STAT_TOP] + boxes[:, cv2.CC_STAT_HEIGHT]).max()) + grow
    x1 = int((boxes[:, cv2.CC_STAT_LEFT] + boxes[:, cv2.CC_STAT_WIDTH]).max()) + grow
    y0, y1 = _snap(y0, y1, h, align)
    x0, x1 = _snap(x0, x1, w, align)
    return y0, y1, x0, x1


def _snap(lo: int, hi: int, n: int, align: int) -> tuple[int, int]:
    """[lo, hi) grown to a side of whole READ_SIDE_STEPs (or the page's side) and moved to start
    on a multiple of ``align``, inside [0, n).

    The net pads its input to whole cells of its grid, so those are filled with the page, not
    blank. And the CPU backends set up their kernels once per input size (about 45 ms the
    first time, at 512², in bf16): windows of a few sizes hit that cache, windows of any size
    would miss it on nearly every page."""
    if align == 1:
        return lo, min(n, hi)
    lo -= lo % align
    side = -(-(hi - lo) // READ_SIDE_STEP) * READ_SIDE_STEP
    if side >= n:
        return 0, n
    lo = min(lo, (n - side) // align * align)  # moved back inside the page, on the grid
    return lo, lo + side if lo + side >= min(hi, n) else n


def working_page(
    image: np.ndarray,
    params: VectorParams | None = None,
    invert: bool = False,
    align: int | None = 1,
) -> WorkingPage:
    """Check, level and binarise an image, and choose the scale and the window it is read at
    (``align``: the segmenter's stride, None for the whole page); raises VectoriseError for
    input that is no drawing. The batched daemon op calls it too, so the net segments exactly
    what the graph stage reads."""
    prm = params or VectorParams()
    gray, uneven = drawing_gray(image, invert, prm.level)
    paper = paper_grain(gray)
    ink = binarise(gray, paper)
    warnings = check_drawing(gray, ink)
    if uneven:
        warnings.append(uneven_paper_warning(uneven))
    pen = prm.pen_width if prm.pen_width else estimate_pen_width(ink)
    h, w = gray.shape
    scale = PEN_WORKING / pen if prm.rescale and pen > PEN_MAX else 1.0
    work, work_ink, work_pen = gray, ink, pen
    if scale < 1.0:
        scale = max(scale, MIN_SIDE / min(h, w))  # never below the smallest page it reads
        size = (max(MIN_SIDE, round(w * scale)), max(MIN_SIDE, round(h * scale)))
        work = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
        paper = paper_grain(work)
        work_ink, work_pen = binarise(work, paper), pen * scale
    window = reading_window(work, work_ink, paper, align)
    return WorkingPage(gray, ink, pen, warnings, scale, work, work_ink, work_pen, window, paper)


def page_window(page: WorkingPage) -> tuple[np.ndarray, np.ndarray]:
    """The grey working copy and its ink, inside the page's window (contiguous copies)."""
    y0, y1, x0, x1 = page.window
    return (
        np.ascontiguousarray(page.work[y0:y1, x0:x1]),
        np.ascontiguousarray(page.work_ink[y0:y1, x0:x1]),
    )


def segmenter_stride(segmenter: Any) -> int | None:
    """The grid a segmenter's window must lie on: 1 for the classical masks, the net's stride,
    or None (read the whole page) for a segmenter that does not say."""
    if segmenter is None or segmenter == "classical":
        return 1
    return getattr(segmenter, "stride", None)


def _from_window(g: VectorGraph, page: WorkingPage) -> VectorGraph:
    """A graph read from the page's window, in the working copy's pixels and size."""
    y0, y1, x0, x1 = page.window
    h, w = page.work.shape
    if (y0, y1, x0, x1) == (0, h, 0, w):
        return g
    shift = np.array([x0, y0], np.float32)
    g.vertices = np.asarray(g.vertices, np.float32).reshape(-1, 2) + shift
    g.strokes = [np.asarray(s, np.float32).reshape(-1, 2) + shift for s in g.strokes]
    masks = np.zeros((len(g.masks), h, w), np.float32)
    masks[0] = 1.0  # paper outside the window
    masks[:, y0:y1, x0:x1] = g.masks
    g.masks, g.ink, g.width, g.height = masks, page.work_ink, w, h
    return g


def vectorise(
    image: np.ndarray,
    params: VectorParams | None = None,
    segmenter: Any = "auto",
    invert: bool = False,
    progress: Progress | None = None,
    page: WorkingPage | None = None,
) -> VectorGraph:
    """Decoded image -> VectorGraph; raises VectoriseError for input that is no drawing.

    ``segmenter``: "auto" (the shipped U-Net if present, else classical), "classical",
    None (classical), or an object with ``predict(gray) -> (3, H, W)``. ``page``: the
    image's ``working_page``, when the caller has it already.
    """
    prm = params or VectorParams()
    say = progress or _noop
    t0 = time.perf_counter()
    if segmenter == "auto":
        segmenter = default_segmenter()
    if page is not None:
        pg = page
    else:
        align = segmenter_stride(segmenter) if prm.window else None
        pg = working_page(image, prm, invert, align)
    gray, ink = page_window(pg)
    say(0.05, "segmenting")
    probs, name, threshold = _segment(gray, ink, pg.work_pen, segmenter)
    t_seg = time.perf_counter() - t0
    work_prm = VectorParams(
        **{
            **prm.__dict__,
            # The ink-only estimate chose the scale; unless the caller named a pen, the graph
            # stage measures it again on the ink and the masks (see vectorise_masks).
            "pen_width": pg.work_pen if prm.pen_width or pg.scale < 1.0 else None,
            "tolerance": prm.tolerance * pg.scale,
            "vertex_threshold": threshold if prm.vertex_threshold is None else prm.vertex_threshold,
        }
    )
    g = _from_window(
        vectorise_masks(gray, probs, work_prm, say, name, ink, pg.warnings, pg.paper), pg
    )
    if pg.scale < 1.0:
        g = _to_page(g, pg.gray.shape, pg.ink)
    g.timings = {"segmenting": t_seg, **g.timings, "total": time.perf_counter() - t0}
    say(1.0, "done")
    return g
