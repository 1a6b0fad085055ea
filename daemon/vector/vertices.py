"""Vertices (thesis Eq. 3.4): probability-weighted centroids of the vertex mask's islands.

Pixel-centre convention: the centre of pixel (row r, column c) is the point (x=c, y=r).

Two distinct vertices closer than a blob's diameter merge into one peanut-shaped island. We
split such an island where it has a waist: its distance transform then has two plateaus that a
threshold at half the island's peak separates, and every pixel goes to the nearest core.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage.feature import peak_local_max
from skimage.morphology import skeletonize, thin


@dataclass
class Vertices:
    """The vertex set V and, for each vertex, the pixels (its island) it came from."""

    points: np.ndarray  # (N, 2) float32 (x, y)
    labels: np.ndarray  # H x W int32: 0 off-island, k + 1 on vertex k's island
    areas: np.ndarray | None = None  # (N,) pixels per island; None: count them from labels

    def __len__(self) -> int:
        return len(self.points)


def where(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.nonzero`` of a 2-D array (the same rows and columns, in the same order), faster:
    ``flatnonzero`` of a bool map skips most of 2-D ``nonzero``'s work on a full-page label
    map, and the vertex stage asks for a dozen of them per drawing."""
    idx = np.flatnonzero(mask if mask.dtype == bool else mask != 0)
    rows, cols = np.divmod(idx, mask.shape[1])
    return rows, cols


def _split_island(island: np.ndarray, core_fraction: float) -> np.ndarray | None:
    """Sub-labels (1..k) of an island with a waist, or None when it is one blob."""
    # Pad so that the slice border counts as background for the distance transform.
    padded = np.pad(island.astype(np.uint8), 1)
    dist = cv2.distanceTransform(padded, cv2.DIST_L2, 3)[1:-1, 1:-1]
    peak = float(dist.max())
    if peak < 1.5:  # too thin to have a meaningful waist
        return None
    cores, k = ndimage.label(dist >= core_fraction * peak, structure=np.ones((3, 3)))
    if k < 2:
        return None
    # Each island pixel joins its nearest core.
    _, (ri, ci) = ndimage.distance_transform_edt(cores == 0, return_indices=True)
    return np.where(island, cores[ri, ci], 0).astype(np.int32)


def _split_at_peaks(
    prob: np.ndarray, island: np.ndarray, min_distance: float, min_peak: float
) -> np.ndarray | None:
    """Sub-labels (1..k) of an island around its confident probability peaks, or None.

    Three strokes that nearly meet make three junctions a few pixels apart whose discs merge
    into one round island with no waist; the segmenter still puts a peak at each. Peaks
    closer than ``min_distance`` count as one, and each pixel joins its nearest peak."""
    local = np.where(island, prob, 0.0)
    if float(local.max()) - float(local[island].min()) < 1e-3:  # flat (a binary mask): none
        return None
    peaks = peak_local_max(
        local,
        min_distance=max(1, round(min_distance)),
        threshold_abs=min_peak,
        exclude_border=False,
    )
    if len(peaks) < 2:
        return None
    rows, cols = where(island)
    d2 = (rows[:, None] - peaks[None, :, 0]) ** 2 + (cols[:, None] - peaks[None, :, 1]) ** 2
    sub = np.zeros(island.shape, np.int32)
    sub[rows, cols] = d2.argmin(axis=1) + 1
    return sub


def _resplit_at_peaks(
    sub: np.ndarray, prob: np.ndarray, big: float, min_distance: float, min_peak: float
) -> np.ndarray:
    """Sub-labels 1..k again, with each part over ``big`` pixels split at its peaks."""
    out = np.zeros_like(sub)
    n = 0
    for j in range(1, int(sub.max()) + 1):
        part = sub == j
        if not part.any():
            continue
        again = _split_at_peaks(prob, part, min_distance, min_peak) if part.sum() > big else None
        if again is None:
            n += 1
            out[part] = n
        else:
            out[part] = again[part] + n
            n += int(again.max())
    return out


def find_vertices(
    p_vertex: np.ndarray,
    threshold: float = 0.5,
    min_area: int = 2,
    core_fraction: float = 0.75,
    expected_radius: float | None = None,
    faint_fraction: float = 0.25,
    sure_peak: float = 0.8,
    peak_split: float = 0.85,
) -> Vertices:
    """Vertices of a vertex-probability map (H x W float in [0, 1]).

    Islands are the 8-connected components of ``p_vertex > threshold`` with at least
    ``min_area`` pixels; each yields one vertex at its ``p``-weighted centroid, or several when
    it is over 1.5x the area of one vertex's disc (``expected_radius``, else the median
    island) and has a waist (see the module docstring). With ``expected_radius``, a part that
    is still over 1.5 discs is split again at its probability peaks above ``peak_split`` that
    lie 1.5 radii or more apart (``_split_at_peaks``). With ``expected_radius``, a faint
    island, under ``faint_fraction`` of one disc's area and never above ``sure_peak``, is
    dropped: on held-out drawings such islands are almost all false alarms along thick or
    wobbly strokes, where a real vertex gives a full, confident disc. (A stroke end it may
    have marked is still found: the chain tracing makes a vertex of every free trace end.)
    """
    prob = np.asarray(p_vertex, dtype=np.float32)
    binary = prob > threshold
    islands, n = ndimage.label(binary, structure=np.ones((3, 3)))
    if n == 0:
        return Vertices(np.zeros((0, 2), np.float32), np.zeros(prob.shape, np.int32))
    areas = np.bincount(islands.ravel(), minlength=n + 1)
    labels = np.zeros(prob.shape, np.int32)
    next_label = 1
    # Islands much larger than one vertex's disc (or than the typical island) may hold several.
    if expected_radius:
        typical = np.pi * expected_radius**2
    else:
        sizes = areas[1:][areas[1:] >= min_area]
        typical = float(np.median(sizes)) if len(sizes) else 0.0
    slices = ndimage.find_objects(islands)
    faint = np.zeros(n + 1, bool)
    if expected_radius:
        # Per-island peak over the island pixels only (ndimage.maximum sorts the whole map).
        r, c = where(islands)
        peaks = np.zeros(n + 1, np.float32)
        np.maximum.at(peaks, islands[r, c], prob[r, c])
        faint = (areas < faint_fraction * typical) & (peaks < sure_peak)
    for k, sl in enumerate(slices, start=1):
        if sl is None or areas[k] < min_area or faint[k]:
            continue
        island = islands[sl] == k
        sub = _split_island(island, core_fraction) if areas[k] > 1.5 * typical else None
        if sub is None:
            sub = island.astype(np.int32)
        if expected_radius and areas[k] > 1.5 * typical:  # only a big island has a big part
            sub = _resplit_at_peaks(sub, prob[sl], 1.5 * typical, 1.5 * expected_radius, peak_split)
        m = int(sub.max())
        labels[sl][island] = sub[island] + next_label - 1
        next_label += m
    count = next_label - 1
    rows, cols = where(labels)
    lab = labels[rows, cols]
    w = prob[rows, cols].astype(np.float64)
    wsum = np.bincount(lab, weights=w, minlength=count + 1)[1:]
    x = np.bincount(lab, weights=w * cols, minlength=count + 1)[1:] / wsum
    y = np.bincount(lab, weights=w * rows, minlength=count + 1)[1:] / wsum
    areas = np.bincount(lab, minlength=count + 1)[1:]
    return Vertices(np.stack([x, y], axis=1).astype(np.float32), labels, areas)


# ---- degree-2 chain vertices along curved ink -----------------------------------------------


@dataclass
class _Arc:
    path: np.ndarray  # (K, 2) float32 (x, y), ordered
    closed: bool
    nodes: tuple[int | None, int | None]  # branch node at each end, if any


# The 8 neighbours of a pixel in order round it, as offsets into a map padded by 1 px.
_RING = ((0, 0), (0, 1), (0, 2), (1, 2), (2, 2), (2, 1), (2, 0), (1, 0))


def _label8(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """8-connected labels of a bool map numbered in raster order of each piece's first pixel,
    as ``ndimage.label`` numbers them, by OpenCV's labelling (several times faster)."""
    n, lab = cv2.connectedComponents(mask.view(np.uint8), connectivity=8, ltype=cv2.CV_32S)
    if n <= 2:
        return lab, n - 1
    first = lab.ravel()[np.flatnonzero(lab.ravel())]
    _, at = np.unique(first, return_index=True)
    order = np.zeros(n, np.int32)
    order[first[np.sort(at)]] = np.arange(1, n, dtype=np.int32)
    return order[lab], n - 1


def _trace(skeleton: np.ndarray, min_branch: float = 4.0) -> tuple[list[_Arc], np.ndarray]:
    """Cut a one-pixel skeleton at its branch pixels into ordered arcs.

    Returns the arcs and the branch nodes (M, 2) (x, y): each 8-connected cluster of pixels
    with three or more skeleton neighbours is one node, where the vertex mask may have missed
    a junction (or two strokes merge into one blob of ink).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    sk = skeleton.astype(bool)
    # Everything here is counted at the skeleton's pixels alone (a few thousand), not over the
    # page: full-page shifts, labelling and a dilation were 60 % of this function.
    pad = np.pad(sk, 1)
    sr, sc = where(sk)
    # A branch pixel has three or more separate runs of skeleton around it (crossing number):
    # counting neighbours instead would take every staircase step for a junction.
    ring = [pad[sr + dr, sc + dc] for dr, dc in _RING]
    runs = sum((~ring[k] & ring[(k + 1) % 8]).astype(np.int8) for k in range(8))
    is_branch = runs >= 3
    branch = np.zeros_like(sk)
    branch[sr[is_branch], sc[is_branch]] = True
    node_lab, n_nodes = _label8(branch)
    if n_nodes:
        r, c = sr[is_branch], sc[is_branch]
        lab = node_lab[r, c]
        cnt = np.bincount(lab, minlength=n_nodes + 1)[1:]
        nodes = np.stack(
            [
                np.bincount(lab, c, n_nodes + 1)[1:] / cnt,
                np.bincount(lab, r, n_nodes + 1)[1:] / cnt,
            ],
            axis=1,
        ).astype(np.float32)
    else:
        nodes = np.zeros((0, 2), np.float32)
    rows, cols = sr[~is_branch], sc[~is_branch]
    n = len(rows)
    if n == 0:
        return [], nodes
    # Which node touches each arc pixel (for the arc ends): the largest node label among its
    # 3 x 3 neighbours, as a one-pixel dilation of the labels would give.
    lab_pad = np.pad(node_lab, 1)
    near_node = np.max([lab_pad[rows + dr, cols + dc] for dr in range(3) for dc in range(3)], 0)
    h, w = sk.shape
    index = np.full((h + 2, w + 2), -1, np.int64)  # padded: a neighbour off the page is none
    index[rows + 1, cols + 1] = np.arange(n)
    src, dst = [], []
    for dr, dc in ((0, 1), (1, -1), (1, 0), (1, 1)):
        j = index[rows + 1 + dr, cols + 1 + dc]
        hit = j >= 0
        src.append(np.flatnonzero(hit))
        dst.append(j[hit])
    s_, d_ = np.concatenate(src), np.concatenate(dst)
    graph = coo_matrix(
        (np.ones(2 * len(s_)), (np.concatenate([s_, d_]), np.concatenate([d_, s_]))),
        shape=(n, n),
    ).tocsr()
    degree = np.diff(graph.indptr)
    n_comp, comp = connected_components(graph, directed=False)
    order = np.argsort(comp, kind="stable")
    starts = np.searchsorted(comp[order], np.arange(n_comp + 1))
    arcs: list[_Arc] = []
    extra_nodes: list[np.ndarray] = []

    def node_at(e: int) -> int | None:
        k = int(near_node[e])
        return k - 1 if k > 0 else None

    for c in range(n_comp):
        members = order[starts[c] : starts[c + 1]]
        first = int(members[0])
        touching = np.unique(near_node[members])
        closed = bool(np.all(degree[members] == 2)) and len(members) >= 4 and touching.max() == 0
        if closed:
            # A ring: its longest path is only half of it, so walk all the way round.
            ring_walk = _ring_order(graph, first, len(members))
            if ring_walk is not None:
                path = np.stack([cols[ring_walk], rows[ring_walk]], axis=1).astype(np.float32)
                arcs.append(_Arc(path, True, (None, None)))
                continue
            closed = False  # not a simple ring after all (a pixel with 3 links): trace it
        walk_arr = _longest_path(graph, first)
        left = _off_walk(graph, members, walk_arr, max(4, int(np.ceil(min_branch))))
        if closed or not left:
            path = np.stack([cols[walk_arr], rows[walk_arr]], axis=1).astype(np.float32)
            arcs.append(_Arc(path, closed, (node_at(walk_arr[0]), node_at(walk_arr[-1]))))
            continue
        # The longest path missed part of the piece: a junction the crossing number did not
        # see (two lines merging at a shallow angle, the loop of a "6"). Each missed branch
        # becomes an arc of its own, and the walk is cut where it attaches: a new node.
        cut_at: dict[int, int] = {}  # walk position -> node index
        walk_tree = None
        pos = {int(v): k for k, v in enumerate(walk_arr)}
        for branch, attach in left:
            if attach[0] is not None and attach[1] is not None:
                # Both ends on the walk: a real loop (the "6") strays far from the walk; a
                # second pixel path through the same thick ink stays within a pen width.
                if walk_tree is None:
                    walk_tree = cKDTree(np.stack([cols[walk_arr], rows[walk_arr]], axis=1))
                away, _ = walk_tree.query(np.stack([cols[branch], rows[branch]], axis=1))
                if float(away.max()) <= min_branch:
                    continue
            ends_b: list[int | None] = []
            for e, w in ((branch[0], attach[0]), (branch[-1], attach[1])):
                if w is None:
                    ends_b.append(node_at(e))
                    continue
                k = pos[w]
                if k not in cut_at:
                    cut_at[k] = n_nodes + len(extra_nodes)
                    extra_nodes.append(np.array([cols[w], rows[w]], np.float32))
                ends_b.append(cut_at[k])
            path = np.stack([cols[branch], rows[branch]], axis=1).astype(np.float32)
            arcs.append(_Arc(path, False, (ends_b[0], ends_b[1])))
        bounds = sorted(cut_at)
        pieces = np.split(np.arange(len(walk_arr)), bounds)
        for k, piece in enumerate(pieces):
            # each piece runs up to and including the next cut pixel: pieces share it
            idx = piece if k == len(bounds) else np.concatenate([piece, [bounds[k]]])
            if len(idx) < 2:
                continue
            lo = node_at(walk_arr[idx[0]]) if k == 0 else cut_at[bounds[k - 1]]
            hi = cut_at[bounds[k]] if k < len(bounds) else node_at(walk_arr[idx[-1]])
            seg = walk_arr[idx]
            path = np.stack([cols[seg], rows[seg]], axis=1).astype(np.float32)
            arcs.append(_Arc(path, False, (lo, hi)))
    if extra_nodes:
        nodes = np.concatenate([nodes.reshape(-1, 2), np.stack(extra_nodes)]).astype(np.float32)
    return arcs, nodes


def _longest_path(graph: Any, start: int) -> np.ndarray:
    """A longest shortest path of ``start``'s piece of a pixel graph, end to end: the far end
    of a search from ``start``, then the far end of a search from there (exact on trees).
    The graph holds both directions of every link, so the directed search is the undirected
    one without scipy symmetrising the whole graph on every call."""
    from scipy.sparse.csgraph import breadth_first_order

    order, _ = breadth_first_order(graph, start, directed=True)
    a = int(order[-1])
    order, pred = breadth_first_order(graph, a, directed=True)
    path = [int(order[-1])]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
    return np.asarray(path)


def _ring_order(graph: Any, start: int, size: int) -> np.ndarray | None:
    """The pixels of a closed one-pixel ring in order round it, or None if it is no ring."""
    walk = [start]
    prev = -1
    cur = start
    for _ in range(size):
        nbrs = graph.indices[graph.indptr[cur] : graph.indptr[cur + 1]]
        step = [int(v) for v in nbrs if v != prev]
        if len(nbrs) != 2 or not step:
            return None
        prev, cur = cur, step[0]
        if cur == start:
            return np.asarray(walk) if len(walk) == size else None
        walk.append(cur)
    return None


def _off_walk(
    graph: Any, members: np.ndarray, walk: np.ndarray, min_pixels: int = 4
) -> list[tuple[np.ndarray, tuple[int | None, int | None]]]:
    """Branches of a skeleton piece that its longest path ``walk`` leaves out.

    Each as (ordered pixels, (walk pixel its first end touches, walk pixel its last end
    touches)), None where an end is free. Branches shorter than ``min_pixels`` are
    staircase corners of the thinning, not lines.
    """
    from scipy.sparse.csgraph import connected_components

    on_walk = np.zeros(graph.shape[0], bool)
    on_walk[walk] = True
    rest = members[~on_walk[members]]
    if len(rest) < min_pixels:
        return []
    sub = graph[rest][:, rest]
    n_sub, lab = connected_components(sub, directed=False)
    out = []
    for c in range(n_sub):
        local = np.flatnonzero(lab == c)
        if len(local) < min_pixels:
            continue
        branch = rest[_longest_path(sub, int(local[0]))]

        def touch(px: int) -> int | None:
            nbrs = graph.indices[graph.indptr[px] : graph.indptr[px + 1]]
            hits = nbrs[on_walk[nbrs]]
            return int(hits[0]) if len(hits) else None

        out.append((branch, (touch(int(branch[0])), touch(int(branch[-1])))))
    return out


# Holes in the traced support no larger than a square half a pen wide are pinholes; a loop's
# counter is larger (session 14, validation split: a whole pen-wide square filled counters at
# pen 8, and scored no better on faint ink once the pen was read from the masks).
HOLE_PENS2 = 0.25


def fill_pinholes(mask: np.ndarray, max_area: float) -> np.ndarray:
    """``mask`` with its enclosed holes of at most ``max_area`` pixels filled.

    Faint ink at a thick pen binarises as a speckled band, and the segmenter's edge mask
    has holes there too (grainy paper makes a few even in full ink); the thinned centreline
    of a band with holes runs round each one, and every hole makes two false junctions and a
    spur. A hole is a 4-connected piece of the background that does not reach the image's
    border; a loop's counter larger than ``max_area`` stays open."""
    mask = np.asarray(mask, bool)
    if max_area < 1:
        return mask
    # The background that reaches the border, flooded away from a page framed in background,
    # leaves the holes; one labelling of those (sparse) gives their areas.
    h, w = mask.shape
    framed = np.ones((h + 2, w + 2), np.uint8)
    framed[1:-1, 1:-1] = ~mask
    cv2.floodFill(framed, None, (0, 0), 0)
    holes = framed[1:-1, 1:-1]
    if not holes.any():
        return mask
    n, lab = cv2.connectedComponents(holes, connectivity=4)
    # Counted and set at the hole pixels alone: a full-page bincount and gather cost 5x more.
    rows, cols = where(holes)
    ids = lab[rows, cols]
    keep = (np.bincount(ids, minlength=n) <= max_area)[ids]
    if not keep.any():
        return mask
    out = mask.copy()
    out[rows[keep], cols[keep]] = True
    return out


THIN_PEN_MAX = 5.0


def centreline(mask: np.ndarray, pen_width: float) -> np.ndarray:
    """A one-pixel skeleton of a bool map: Zhang-Suen thinning, with its pieces re-thinned
    where it left ink uncovered.

    Zhang-Suen is fast but eats into a thin diagonal band from a blunt end (tens of px of a
    2-3 px line at 45 degrees, where the ink was cut at an island or a stroke ends). A piece
    with two pens' worth of inner pixels (not on its outline, where grain sits) farther than
    pen/2 + 2 px from its skeleton is thinned again by Lam-Lee-Suen
    thinning (``skimage.morphology.thin``), which keeps such bands, on that piece's bounding
    box alone: over a whole page it costs ten times as much. Only for pens up to
    ``THIN_PEN_MAX``: a thicker band keeps its skeleton, and there re-thinning found more
    spurs than ink on validation drawings."""
    skeleton = skeletonize(mask)
    if pen_width > THIN_PEN_MAX or not mask.any():
        return skeleton
    far = cv2.distanceTransform((~skeleton).astype(np.uint8), cv2.DIST_L2, 3)
    uncovered = mask & (far > max(pen_width / 2, 1.0) + 2.0)
    if not uncovered.any():
        return skeleton
    # Only the band's inner pixels count (not its edge, where grain or a ragged outline sits).
    uncovered &= cv2.distanceTransform(mask.view(np.uint8), cv2.DIST_L2, 3) > 1.2
    if not uncovered.any():
        return skeleton
    pieces, n = _label8(mask)
    lost = np.bincount(pieces[uncovered], minlength=n + 1)
    bad = np.flatnonzero(lost >= 2 * pen_width)  # an eaten stretch is pens long
    slices = ndimage.find_objects(pieces)
    for k in bad[bad > 0]:
        sl = slices[k - 1]
        piece = pieces[sl] == k
        skeleton[sl][piece] = thin(piece)[piece]
    return skeleton


@dataclass
class Chains:
    """Degree-2 chain vertices and the pairs they may form (their trace neighbours)."""

    points: np.ndarray  # (K, 2) float32 (x, y); vertex index = number of islands + k
    links: set[tuple[int, int]]  # consecutive vertices (i < j) along each traced piece


def chain_vertices(
    p_edge: np.ndarray,
    vertices: Vertices,
    tolerance: float = 0.5,
    edge_threshold: float = 0.5,
    min_gap: float = 2.0,
    pen_width: float = 1.0,
    ink: np.ndarray | None = None,
) -> Chains:
    """Degree-2 vertices that let straight pair tests follow curved ink.

    Curvature-driven placement on the traced edge mask: thin each edge-mask piece between
    vertex islands to its centreline, simplify that polyline to ``tolerance`` px
    (Douglas-Peucker), and add its corners as vertices. A piece end that no island covers
    (a stroke end the vertex mask missed) becomes a vertex too. The traced support is the
    edge mask together with the ink ``ink`` when given. A chain vertex may only pair
    with its neighbours along the trace (another chain vertex, or the island where the trace
    ends): that is what keeps chords and cross-links between chains out of the graph.
    """
    n_isl = len(vertices)
    empty = Chains(np.zeros((0, 2), np.float32), set())
    islands = vertices.labels > 0
    # Cut the ink well clear of each island: at a sharp corner the ink bulges past the
    # vertex disc, and a trace that slipped round the disc would join two edges in one.
    grow = 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1))
    grown = cv2.dilate(islands.astype(np.uint8), kernel) > 0
    # Trace the edge mask and the ink together: where the segmenter under-responds on real
    # ink, the trace still offers the pair, and the feedback loop can then accept it.
    support = p_edge > edge_threshold if ink is None else (p_edge > edge_threshold) | ink
    support = fill_pinholes(support, HOLE_PENS2 * pen_width**2)
    edge_bin = support & ~grown
    if not edge_bin.any():
        return empty
    skeleton = centreline(edge_bin, pen_width)
    # Distance from each pixel to the nearest island, and which island that is.
    # Distance to the nearest island (cv2: fast); which island, by a k-d tree of island pixels.
    if islands.any():
        near_island = cv2.distanceTransform((~islands).astype(np.uint8), cv2.DIST_L2, 5)
        ir, ic = where(islands)
        island_tree = cKDTree(np.stack([ic, ir], axis=1))
        island_of = vertices.labels[ir, ic] - 1
    else:
        near_island = np.full(islands.shape, np.inf, np.float32)
        island_tree = None
    radii = island_radii(vertices)
    reach = (float(radii.max()) if len(radii) else 0.0) + grow + min_gap
    # Thinning bends a line's last pen/2 px towards a corner of its flat end: corners that
    # close to an island or to a free end are artefacts, not curvature.
    hook = max(pen_width / 2, grow) + min_gap
    arcs, nodes = _trace(skeleton, min_branch=pen_width + 2.0)
    pts: list[np.ndarray] = []
    traces: list[list[int]] = []  # vertex indices along each trace

    def island_at(x: float, y: float) -> int | None:
        xi, yi = int(round(x)), int(round(y))
        if island_tree is None or near_island[yi, xi] > reach:
            return None
        return int(island_of[island_tree.query((xi, yi))[1]])

    # Thinning eats into a line's blunt end, several px on a diagonal one: where the ink was
    # cut at an island's edge, the trace can stop beyond ``reach``. An end that still has
    # unbroken ink (the traced support) straight to an island a little further is that island.
    far_reach = reach + pen_width + 4.0

    def island_by_ink(x: float, y: float) -> int | None:
        isl = island_at(x, y)
        xi, yi = int(round(x)), int(round(y))
        if isl is not None or island_tree is None or near_island[yi, xi] > far_reach:
            return isl
        k = island_tree.query((xi, yi))[1]
        ok = _on_ink(support, np.array([xi, yi], np.float64), island_tree.data[k])
        return int(island_of[k]) if ok else None

    def end_vertex_of(arc: _Arc, side: int) -> int | None:
        """The vertex an arc's end runs into: its branch node's, or an island's."""
        node = arc.nodes[side]
        return (
            node_vertex[node] if node is not None else island_by_ink(*arc.path[-1 if side else 0])
        )

    # Branch nodes near an island are that island; the others are new vertices.
    node_vertex: list[int] = []
    for x, y in nodes:
        isl = island_at(x, y)
        if isl is None:
            node_vertex.append(n_isl + len(pts))
            pts.append(np.array([x, y], np.float32))
        else:
            node_vertex.append(isl)
    all_points = lambda k: vertices.points[k] if k < n_isl else pts[k - n_isl]  # noqa: E731
    # A trace that brushes past an island (it slipped round a small disc at a sharp corner)
    # is cut there, so that its two sides become two edges of that vertex.
    # Only a third island counts: a short piece between two islands runs close to both of
    # them all along, and cutting it there would lose the edge it traces.
    pieces: list[_Arc] = []
    for arc in arcs:
        d = near_island[arc.path[:, 1].astype(int), arc.path[:, 0].astype(int)]
        touch = d <= grow + 1.5
        touch[[0, -1]] = False
        if touch.any() and not arc.closed and island_tree is not None:
            own = {end_vertex_of(arc, side) for side in (0, 1)}
            at = np.flatnonzero(touch)
            which = island_of[island_tree.query(arc.path[at])[1]]
            touch[at[np.isin(which, [v for v in own if v is not None and v < n_isl])]] = False
        if arc.closed or not touch.any():
            pieces.append(arc)
            continue
        runs = np.split(np.arange(len(arc.path)), np.flatnonzero(np.diff(touch.astype(int))) + 1)
        runs = [r for r in runs if not touch[r[0]]]
        for k, r in enumerate(runs):
            nodes_k = (
                arc.nodes[0] if k == 0 else None,
                arc.nodes[1] if k == len(runs) - 1 else None,
            )
            pieces.append(_Arc(arc.path[r], False, nodes_k))
    for arc in pieces:
        path, closed = arc.path, arc.closed
        # A trace that runs into an island or a branch node starts (or ends) at that vertex,
        # so the simplification measures its corners from where the edge will really start.
        end_vertex: list[int | None] = [None, None]
        if not closed:
            end_vertex = [end_vertex_of(arc, 0), end_vertex_of(arc, 1)]
            if end_vertex[0] is not None:
                path = np.concatenate([all_points(end_vertex[0])[None], path])
            if end_vertex[1] is not None:
                path = np.concatenate([path, all_points(end_vertex[1])[None]])
            length = float(np.hypot(*np.diff(path, axis=0).T).sum())
            if (end_vertex[0] is None) != (end_vertex[1] is None) and length < hook:
                continue  # a thinning spur
        if len(path) < 2:
            continue
        poly = cv2.approxPolyDP(
            path.astype(np.float32).reshape(-1, 1, 2), tolerance, closed
        ).reshape(-1, 2)
        if closed and len(poly) < 3:
            poly = path[np.linspace(0, len(path) - 1, 4)[:3].astype(int)]
        free_ends = (
            []
            if closed
            else [e for side, e in ((0, poly[0]), (1, poly[-1])) if end_vertex[side] is None]
        )
        seq: list[int] = []
        for k, pt in enumerate(poly):
            if not closed and k in (0, len(poly) - 1):
                v = end_vertex[0 if k == 0 else 1]
                if v is not None:
                    seq.append(v)
                    continue
            elif float(near_island[int(pt[1]), int(pt[0])]) < hook:
                # A corner this close to an island is where the trace bends round it: the
                # trace passes through that vertex.
                isl = island_at(float(pt[0]), float(pt[1]))
                if isl is not None and (not seq or seq[-1] != isl):
                    seq.append(isl)
                continue
            elif any(np.hypot(*(pt - e)) < hook for e in free_ends):
                continue
            seq.append(n_isl + len(pts))
            pts.append(pt.astype(np.float32))
        if closed and len(seq) > 2:
            seq.append(seq[0])
        traces.append(seq)
    arr = np.asarray(pts, np.float32).reshape(-1, 2)
    # Two traced pieces that run side by side may both put a corner at one place: keep one.
    alias = np.arange(n_isl + len(arr))
    for a, b in sorted(cKDTree(arr).query_pairs(min_gap)) if len(arr) else []:
        ra, rb = alias[n_isl + a], alias[n_isl + b]
        if ra != n_isl + a or rb != n_isl + b:
            continue
        alias[n_isl + b] = n_isl + a
    keep = alias[n_isl:] == np.arange(n_isl, n_isl + len(arr))
    new_index = np.full(len(alias), -1)
    new_index[:n_isl] = np.arange(n_isl)
    new_index[n_isl:][keep] = n_isl + np.arange(int(keep.sum()))
    links: set[tuple[int, int]] = set()
    for seq in traces:
        mapped = [int(new_index[alias[v]]) for v in seq]
        for a, b in zip(mapped[:-1], mapped[1:], strict=True):
            if a != b:
                links.add((min(a, b), max(a, b)))
    return Chains(arr[keep], links)


def _on_ink(support: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether the straight line from a to b (x, y) runs on ``support`` all the way."""
    steps = int(np.ceil(2 * np.hypot(*(b - a)))) + 1
    t = np.linspace(0.0, 1.0, steps)[:, None]
    q = np.round(a + t * (b - a)).astype(int)
    h, w = support.shape
    if (q < 0).any() or (q[:, 0] >= w).any() or (q[:, 1] >= h).any():
        return False
    return bool(support[q[:, 1], q[:, 0]].all())


def island_radii(vertices: Vertices) -> np.ndarray:
    """Equivalent-disc radius of each vertex's island (0 for none), px."""
    n = len(vertices)
    areas = vertices.areas
    if areas is None:
        areas = np.bincount(vertices.labels.ravel(), minlength=n + 1)[1 : n + 1]
    return np.sqrt(np.asarray(areas, np.float64) / np.pi)
