"""Ground-truth vertices, graph and label map of a drawing (§3.4.1).

Vertices are stroke endpoints, sharp corners (windowed turning angle above
~45°) and every stroke intersection. Intersections are found through a uniform
spatial grid: only segments that share a grid cell are tested, so the cost
grows with the number of nearby pairs, not with all O(n²) segment pairs.
Vertices closer than one disc radius are merged (their discs would make one
blob anyway). The label map is 0 background, 1 edge (ink), 2 vertex (a disc of
radius tied to the pen width around each vertex, painted over the ink).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

BACKGROUND, EDGE, VERTEX = 0, 1, 2
CORNER_DEGREES = 45.0
INK_THRESHOLD = 0.4  # coverage above which a pixel counts as ink
GRID_CELL = 16.0  # px; the spatial index's cell for the intersection search


def disc_radius(pen_width: float) -> float:
    """Radius of a vertex disc: it must reach past the ink on both sides of the line."""
    return 0.5 * pen_width + 2.0


def corner_window(pen_width: float) -> float:
    """Arc length over which turning is measured: hand wobble below it is not a corner."""
    return max(4.0, 1.2 * pen_width)


@dataclass
class Candidate:
    xy: np.ndarray  # (2,)
    stroke: int
    s: float  # arc length along the stroke where the vertex sits
    kind: str  # "end", "corner", "cross"


def arc_length(stroke: np.ndarray) -> np.ndarray:
    seg = np.linalg.norm(np.diff(stroke.astype(np.float64), axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def is_closed(stroke: np.ndarray, pen_width: float) -> bool:
    return len(stroke) > 3 and float(np.linalg.norm(stroke[0] - stroke[-1])) <= max(
        1.0, 0.5 * pen_width
    )


def corners(stroke: np.ndarray, window: float, closed: bool) -> list[tuple[float, np.ndarray]]:
    """(arc length, point) of each corner: local maxima of the turning angle above 45°."""
    s = arc_length(stroke)
    total = float(s[-1])
    if total < 2 * window:
        return []
    # Sample the turning at every polyline point and at 1-px steps in between.
    fine = np.union1d(s, np.arange(0.0, total, 1.0))
    x = np.interp(fine, s, stroke[:, 0])
    y = np.interp(fine, s, stroke[:, 1])

    def at(t: np.ndarray) -> np.ndarray:
        if closed:
            t = np.mod(t, total)
        return np.stack([np.interp(t, s, stroke[:, 0]), np.interp(t, s, stroke[:, 1])], axis=1)

    here = np.stack([x, y], axis=1)
    back = here - at(fine - window)
    fwd = at(fine + window) - here
    nb = np.linalg.norm(back, axis=1)
    nf = np.linalg.norm(fwd, axis=1)
    ok = (nb > 1e-6) & (nf > 1e-6)
    if not closed:
        ok &= (fine >= window) & (fine <= total - window)
    cos = np.where(ok, (back * fwd).sum(axis=1) / np.maximum(nb * nf, 1e-12), 1.0)
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    hot = angle > CORNER_DEGREES
    found = []
    # Each run of consecutive hot samples is one corner, at its sharpest sample.
    edges = np.flatnonzero(np.diff(np.concatenate([[0], hot.astype(np.int8), [0]])))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        i = a + int(np.argmax(angle[a:b]))
        found.append((float(fine[i]), here[i].astype(np.float64)))
    if closed and len(found) >= 2 and hot[0] and hot[-1]:
        # A run that wraps around the start of a closed stroke was counted twice.
        found.pop()
    return found


def _segments(strokes: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All segments as (a, b) endpoints, their stroke id, index within the stroke, and start s."""
    a, b, sid, idx, s0 = [], [], [], [], []
    for k, st in enumerate(strokes):
        if len(st) < 2:
            continue
        s = arc_length(st)
        a.append(st[:-1])
        b.append(st[1:])
        sid.append(np.full(len(st) - 1, k))
        idx.append(np.arange(len(st) - 1))
        s0.append(s[:-1])
    if not a:
        z = np.zeros((0, 2))
        return z, z, np.zeros(0, int), np.zeros((0, 2))
    seg_a = np.concatenate(a).astype(np.float64)
    seg_b = np.concatenate(b).astype(np.float64)
    meta = np.stack([np.concatenate(sid), np.concatenate(idx)], axis=1)
    return seg_a, seg_b, meta, np.concatenate(s0)[:, None]


def grid_candidate_pairs(seg_a: np.ndarray, seg_b: np.ndarray, cell: float) -> np.ndarray:
    """Pairs (i<j) of segments whose bounding boxes share a grid cell (the spatial index)."""
    if len(seg_a) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    lo = np.floor(np.minimum(seg_a, seg_b) / cell).astype(np.int64)
    hi = np.floor(np.maximum(seg_a, seg_b) / cell).astype(np.int64)
    nx = hi[:, 0] - lo[:, 0] + 1
    ny = hi[:, 1] - lo[:, 1] + 1
    count = nx * ny
    seg = np.repeat(np.arange(len(seg_a)), count)
    # Enumerate the cells of each bounding box without a Python loop.
    offset = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    cx = lo[seg, 0] + offset % nx[seg]
    cy = lo[seg, 1] + offset // nx[seg]
    key = (cx + (1 << 20)) * (1 << 21) + (cy + (1 << 20))
    order = np.argsort(key, kind="stable")
    key, seg = key[order], seg[order]
    starts = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
    ends = np.concatenate([starts[1:], [len(key)]])
    pairs = []
    for a, b in zip(starts, ends, strict=True):
        m = b - a
        if m < 2:
            continue
        i, j = np.triu_indices(m, 1)
        pairs.append(np.stack([seg[a + i], seg[a + j]], axis=1))
    if not pairs:
        return np.zeros((0, 2), dtype=np.int64)
    p = np.sort(np.concatenate(pairs), axis=1)
    return np.unique(p, axis=0)


def intersections(
    strokes: list[np.ndarray], closed: list[bool], cell: float = GRID_CELL
) -> list[tuple[int, float, int, float, np.ndarray]]:
    """Proper crossings as (stroke1, s1, stroke2, s2, point); neighbouring segments are skipped."""
    seg_a, seg_b, meta, s0 = _segments(strokes)
    pairs = grid_candidate_pairs(seg_a, seg_b, cell)
    if len(pairs) == 0:
        return []
    i, j = pairs[:, 0], pairs[:, 1]
    same = meta[i, 0] == meta[j, 0]
    gap = np.abs(meta[i, 1] - meta[j, 1])
    nseg = np.array([max(len(s) - 1, 0) for s in strokes])[meta[i, 0]]
    closed_arr = np.array(closed)[meta[i, 0]]
    adjacent = same & ((gap <= 1) | (closed_arr & (gap == nseg - 1)))
    i, j = i[~adjacent], j[~adjacent]
    p, r = seg_a[i], seg_b[i] - seg_a[i]
    q, d = seg_a[j], seg_b[j] - seg_a[j]
    denom = r[:, 0] * d[:, 1] - r[:, 1] * d[:, 0]
    qp = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[:, 0] * d[:, 1] - qp[:, 1] * d[:, 0]) / denom
        u = (qp[:, 0] * r[:, 1] - qp[:, 1] * r[:, 0]) / denom
    hit = (np.abs(denom) > 1e-12) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    out = []
    len_i = np.linalg.norm(r, axis=1)
    len_j = np.linalg.norm(d, axis=1)
    for k in np.flatnonzero(hit):
        point = p[k] + t[k] * r[k]
        out.append(
            (
                int(meta[i[k], 0]),
                float(s0[i[k], 0] + t[k] * len_i[k]),
                int(meta[j[k], 0]),
                float(s0[j[k], 0] + u[k] * len_j[k]),
                point,
            )
        )
    return out


def touches(
    strokes: list[np.ndarray],
    closed: list[bool],
    pen_width: float,
    points: list[tuple[int, float, np.ndarray]],
) -> list[tuple[int, float, int, float, np.ndarray]]:
    """T-junctions: points that land on another stroke's ink without crossing it.

    ``points`` are (stroke, s, xy): stroke ends and corners. As (stroke of the point, its
    s, stroke touched, s there, foot point). A point counts when it lies within
    a pen width (plus the anti-aliasing margin) of a segment (the two lines' ink then
    meets), that segment is not next to the point along its own stroke (measured round a
    closed stroke), and the foot is not itself near an end of the touched stroke (two ends
    that meet are one vertex already, merged by distance).
    """
    seg_a, seg_b, meta, s0 = _segments(strokes)
    if len(seg_a) == 0:
        return []
    reach = pen_width + 2.0
    d = seg_b - seg_a
    length = np.linalg.norm(d, axis=1)
    lo, hi = np.minimum(seg_a, seg_b) - reach, np.maximum(seg_a, seg_b) + reach
    arc = [arc_length(st) for st in strokes]
    out = []
    for k, s_here, here in points:
        here = np.asarray(here, np.float64)
        near = np.flatnonzero(np.all((here >= lo) & (here <= hi), axis=1))
        if len(near) == 0:
            continue
        t = np.clip(
            np.einsum("ij,ij->i", here - seg_a[near], d[near])
            / np.maximum(length[near] ** 2, 1e-12),
            0.0,
            1.0,
        )
        foot = seg_a[near] + t[:, None] * d[near]
        dist = np.linalg.norm(foot - here, axis=1)
        s_foot = s0[near, 0] + t * length[near]
        other = meta[near, 0]
        # On its own stroke, only a part far along the stroke can be touched (a "6").
        along = np.abs(s_foot - s_here)
        if closed[k]:
            along = np.minimum(along, float(arc[k][-1]) - along)
        own_far = along > 3.0 * reach
        ok = (dist <= reach) & ((other != k) | own_far)
        if not ok.any():
            continue
        best = near[ok][np.argmin(dist[ok])]
        j = int(np.flatnonzero(near == best)[0])
        touched = int(other[j])
        total = float(arc[touched][-1])
        if not closed[touched] and min(s_foot[j], total - s_foot[j]) <= reach:
            continue
        out.append((k, s_here, touched, float(s_foot[j]), foot[j]))
    return out


def find_graph(
    strokes: list[np.ndarray], pen_width: float
) -> tuple[np.ndarray, list[tuple[int, int]], list[str]]:
    """Vertices (N,2), edges between consecutive vertices along strokes, and vertex kinds."""
    closed = [is_closed(s, pen_width) for s in strokes]
    cands: list[Candidate] = []
    window = corner_window(pen_width)
    totals = [0.0] * len(strokes)  # each stroke's length
    for k, st in enumerate(strokes):
        if len(st) == 0:
            continue
        s = arc_length(st)
        totals[k] = float(s[-1])
        if not closed[k]:
            cands.append(Candidate(st[0].astype(np.float64), k, 0.0, "end"))
            if len(st) > 1 and s[-1] > 0:
                cands.append(Candidate(st[-1].astype(np.float64), k, float(s[-1]), "end"))
        for sc, xy in corners(st, window, closed[k]):
            cands.append(Candidate(xy, k, sc, "corner"))
    crossing_ids: list[tuple[int, int]] = []
    crossings = intersections(strokes, closed)
    for k1, s1, k2, s2, xy in crossings:
        crossing_ids.append((len(cands), len(cands) + 1))
        cands.append(Candidate(xy, k1, s1, "cross"))
        cands.append(Candidate(xy, k2, s2, "cross"))
    # A T-junction splits the touched stroke where the end lands: the end's vertex moves to
    # the foot on the touched stroke (the junction is on that line, which the stem's end
    # may stop short of) and joins a new vertex there: one degree-3 junction. A corner
    # whose tip lands on another stroke's ink is the same in the raster (a degree-4
    # junction), unless its own stroke crosses that one nearby: that crossing is the vertex.
    crossed: dict[tuple[int, int], list[float]] = {}
    for k1, s1, k2, s2, _ in crossings:
        crossed.setdefault((k1, k2), []).append(s1)
        crossed.setdefault((k2, k1), []).append(s2)
    reach = pen_width + 2.0

    def apart(k: int, a: float, b: float) -> float:
        gap = abs(a - b)
        return min(gap, totals[k] - gap) if closed[k] else gap

    landing = {(c.stroke, c.s): n for n, c in enumerate(cands) if c.kind in ("end", "corner")}
    points = [(c.stroke, c.s, c.xy) for c in cands if c.kind in ("end", "corner")]
    for k1, s1, k2, s2, foot in touches(strokes, closed, pen_width, points):
        here = landing[(k1, s1)]
        if cands[here].kind == "corner" and any(
            apart(k1, s, s1) <= 2.0 * reach for s in crossed.get((k1, k2), [])
        ):
            continue
        cands[here].xy = np.asarray(foot, np.float64)
        crossing_ids.append((here, len(cands)))
        cands.append(Candidate(np.asarray(foot, np.float64), k2, s2, "cross"))
    if not cands:
        return np.zeros((0, 2), np.float32), [], []

    # Merge candidates closer than a disc radius (union-find over KD-tree neighbour pairs).
    xy = np.array([c.xy for c in cands])
    parent = np.arange(len(cands))

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    tree = cKDTree(xy)
    links = list(tree.query_pairs(disc_radius(pen_width)))
    # Stroke ends whose ink blobs touch are one vertex (two strokes drawn to meet at a
    # corner rarely meet exactly): within a pen width plus the anti-aliasing margin.
    is_end = np.array([c.kind == "end" for c in cands])
    links += [(a, b) for a, b in tree.query_pairs(pen_width + 2.0) if is_end[a] and is_end[b]]
    links += crossing_ids
    for a, b in links:
        ra, rb = root(a), root(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([root(a) for a in range(len(cands))])
    uniq, label = np.unique(roots, return_inverse=True)
    vertices = np.zeros((len(uniq), 2))
    np.add.at(vertices, label, xy)
    vertices /= np.bincount(label)[:, None]
    rank = {"cross": 3, "corner": 2, "end": 1}
    kinds = [""] * len(uniq)
    for c, v in zip(cands, label, strict=True):
        if rank[c.kind] > rank.get(kinds[v], 0):
            kinds[v] = c.kind

    # Edges: consecutive vertices along each stroke (closed strokes wrap around). A piece
    # that returns to its start vertex (a loop) or doubles an existing edge gets degree-2
    # "mid" vertices along it, so that the graph can say it: (u, u) is no edge, and the
    # edge list is a set. Mid vertices are no corners: the label map paints no disc there.
    per_stroke: dict[int, list[tuple[float, int]]] = {}
    for c, v in zip(cands, label, strict=True):
        per_stroke.setdefault(c.stroke, []).append((c.s, int(v)))
    points = [tuple(p) for p in vertices]
    edges: set[tuple[int, int]] = set()
    shortest = 2.0 * disc_radius(pen_width)  # a piece inside one vertex blob is no edge
    for k, items in per_stroke.items():
        items.sort()
        st = strokes[k].astype(np.float64)
        arc = arc_length(st)
        total = float(arc[-1])
        if closed[k] and len(items) >= 1:
            items.append((items[0][0] + total, items[0][1]))
        for (su, u), (sv, v) in zip(items[:-1], items[1:], strict=True):
            key = (min(u, v), max(u, v))
            if u != v and key not in edges:
                edges.add(key)
                continue
            if sv - su <= shortest:
                continue
            n_mid = 2 if u == v else 1
            chain = [u]
            for f in np.arange(1, n_mid + 1) / (n_mid + 1):
                at = (su + f * (sv - su)) % total if total > 0 else 0.0
                points.append(
                    (float(np.interp(at, arc, st[:, 0])), float(np.interp(at, arc, st[:, 1])))
                )
                kinds.append("mid")
                chain.append(len(points) - 1)
            chain.append(v)
            for a, b in zip(chain[:-1], chain[1:], strict=True):
                edges.add((min(a, b), max(a, b)))
    return np.asarray(points, np.float32).reshape(-1, 2), sorted(edges), kinds


def disc_vertices(vertices: np.ndarray, kinds: list[str]) -> np.ndarray:
    """The vertices that get a disc in the label map: all but the degree-2 "mid" ones."""
    keep = np.array([k != "mid" for k in kinds], bool)
    return np.asarray(vertices).reshape(-1, 2)[keep] if len(kinds) else np.zeros((0, 2), np.float32)


def label_map(coverage: np.ndarray, vertices: np.ndarray, pen_width: float) -> np.ndarray:
    """0 background / 1 edge (ink) / 2 vertex disc, as H×W uint8."""
    labels = np.where(coverage >= INK_THRESHOLD, EDGE, BACKGROUND).astype(np.uint8)
    shift = 4
    r = int(round(disc_radius(pen_width) * (1 << shift)))
    for x, y in vertices:
        centre = (int(round(x * (1 << shift))), int(round(y * (1 << shift))))
        cv2.circle(labels, centre, r, VERTEX, -1, cv2.LINE_8, shift)
    return labels
