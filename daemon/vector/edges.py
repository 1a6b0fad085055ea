"""Edges (thesis Eqs 3.5-3.9): the β-wide rectangle response and the feedback loop.

η_β(u, v) (Eq. 3.5) is the mean of the edge mask over a rectangle of width β centred on the
segment u→v. The rectangle's ends lie inside the vertex islands, where the segmenter says
"vertex", not "edge"; so within an island's radius of u or v the vertex probability counts too.
We integrate by the midpoint rule on a grid of 0.5 px along and ≈0.5 px across, with bilinear
samples, so that η is a smooth function of the sub-pixel vertex positions.

Naive inference (Eq. 3.6) keeps the pairs with η > τ. The feedback loop (Eqs 3.8, 3.9) keeps a
threshold per pair, renders the graph with OpenCV at the drawing's pen width, and moves each
threshold by ±λ by the sign of the residual I − Î (ink minus rendering). The thesis reads the
residual "at u and at v"; a vertex lies on ink whatever the edges do, so we read it on the two
halves of the pair's rectangle, leaving out the vertex discs: a drawn pair whose both halves
are ink-free (max < -m, with ink grown by one pixel, so that a chord a fraction of a pixel off
a thin line does not count) is a false positive and its threshold rises; an undrawn pair
whose both halves are undrawn ink (min > m) is a false negative and its threshold falls.

Which pairs may be edges (applied identically on the naive and the pruned path):
* a pair of consecutive vertices along a traced piece of the edge mask (``chain_links``,
  from ``daemon.vector.vertices.chain_vertices``): this is edge-mask connectivity between
  vertex islands, refined to the degree-2 chain vertices that follow curves;
* a pair whose islands (nearly) touch, less than a pen width plus 2 px apart (closer than
  the trace can see a piece of ink between them), unless its segment passes within
  max(1.5, pen/2) px of a third vertex (the shortcut over a chain u-v-w) or crosses more than
  max(2, pen/2) px of paper (off both edge mask and ink);
* and not a pair with η ≤ ``eta_floor``, which no threshold ever reaches.
Of the accepted edges, one that a path of shorter accepted edges already follows (every vertex
of the path within pen/2 + 2 px of it) is a chord over a curve, and goes.

Speed: all O(n²) pairs is the seed's baseline (``naive=True``: η of every pair is computed,
then the rules apply). The default computes η only for the admissible pairs, which the rules
would keep anyway, so both give the same graph.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

STEP = 0.5  # integration step along and across the rectangle, px
CHUNK_SAMPLES = 1 << 21  # bound the memory of one batch of rectangle samples


@dataclass
class EdgeParams:
    beta: float = 1.8  # rectangle width β, px
    tau: float = 0.35  # initial threshold τ
    lam: float = 0.05  # threshold step λ
    i_max: int = 10  # feedback iterations (0: naive inference, Eq. 3.6)
    eta_floor: float = 0.1  # pairs at or below this response are never edges
    tau_min: float = 0.1  # thresholds never fall below this (keeps eta_floor exact)
    residual_margin: float = 0.3  # |mean residual| a half-rectangle needs to count
    max_gap: float = 2.0  # px of paper a pair may cross (at least pen/2)
    naive: bool = False  # test all O(n²) pairs instead of the pruned candidates


@dataclass
class EdgeResult:
    edges: list[tuple[int, int]]
    history: list[list[tuple[int, int]]] = field(default_factory=list)  # E^(0) .. E^(i_max)
    iterations: int = 0  # updates actually run before the loop settled
    candidates: int = 0  # pairs whose η was computed
    eta: dict[tuple[int, int], float] = field(default_factory=dict)


# ---- rectangle sampling ---------------------------------------------------------------------


@dataclass
class _Samples:
    """Sample points of a batch of rectangles, laid out as OpenCV remap maps."""

    owner: np.ndarray  # (S,) pair index of each sample
    map_x: np.ndarray  # (rows, REMAP_COLS) float32 x of each sample (padded)
    map_y: np.ndarray
    along_u: np.ndarray  # (S,) distance from u along the segment, px
    along_v: np.ndarray  # (S,) distance from v along the segment, px
    count: np.ndarray  # (M,) samples per pair


REMAP_COLS = 4096  # cv2.remap maps must stay below 32767 in each dimension
REMAP_MAX_SIDE = 32767  # ... and so must its source image


def _across_offsets(beta: float) -> np.ndarray:
    n = max(1, round(beta / STEP))
    return ((np.arange(n) + 0.5) / n - 0.5) * beta


def _sample(points: np.ndarray, pairs: np.ndarray, beta: float, shape: tuple[int, int]) -> _Samples:
    p, q = points[pairs[:, 0]].astype(np.float64), points[pairs[:, 1]].astype(np.float64)
    d = q - p
    length = np.hypot(d[:, 0], d[:, 1])
    n_along = np.maximum(2, np.ceil(length / STEP).astype(np.int64))
    offsets = _across_offsets(beta)
    n_w = len(offsets)
    owner_a = np.repeat(np.arange(len(pairs)), n_along)
    first = np.concatenate([[0], np.cumsum(n_along)[:-1]])
    k = np.arange(len(owner_a)) - first[owner_a]
    t = (k + 0.5) / n_along[owner_a]
    unit = d / np.maximum(length, 1e-9)[:, None]
    normal = np.stack([-unit[:, 1], unit[:, 0]], axis=1)
    centre = p[owner_a] + t[:, None] * d[owner_a]
    # (along samples) x (across offsets), pair-major so each pair's samples are contiguous.
    pts = centre[:, None, :] + offsets[None, :, None] * normal[owner_a][:, None, :]
    pts = pts.reshape(-1, 2)
    owner = np.repeat(owner_a, n_w)
    along = np.repeat(t * length[owner_a], n_w)
    n = len(pts)
    rows = max(1, -(-n // REMAP_COLS))
    mx = np.zeros(rows * REMAP_COLS, np.float32)
    my = np.zeros(rows * REMAP_COLS, np.float32)
    mx[:n], my[:n] = pts[:, 0], pts[:, 1]
    return _Samples(
        owner,
        mx.reshape(rows, REMAP_COLS),
        my.reshape(rows, REMAP_COLS),
        along,
        np.repeat(length, n_along * n_w) - along,
        n_along * n_w,
    )


def _gather(s: _Samples, image: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float32 H x W image at every sample point (edges replicated)."""
    if max(image.shape) >= REMAP_MAX_SIDE:
        # cv2.remap refuses sources this long (a strip within the pixel limit): scipy's
        # order-1 spline is the same bilinear sampling, on the same pixel-centre grid.
        n = len(s.owner)
        coords = [s.map_y.ravel()[:n], s.map_x.ravel()[:n]]
        return ndimage.map_coordinates(image, coords, order=1, mode="nearest").astype(np.float64)
    out = cv2.remap(image, s.map_x, s.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.ravel()[: len(s.owner)].astype(np.float64)


def _mean_per_pair(s: _Samples, values: np.ndarray, m: int) -> np.ndarray:
    return np.bincount(s.owner, weights=values, minlength=m) / np.maximum(s.count, 1)


def edge_response(
    p_edge: np.ndarray,
    p_vertex: np.ndarray,
    points: np.ndarray,
    radii: np.ndarray,
    pairs: np.ndarray,
    beta: float = 1.8,
    ink: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """η_β (Eq. 3.5) for each pair (M, 2) of ``points``, and its longest gap in px.

    ``radii`` are the vertex islands' radii. The gap is the longest run of the segment whose
    cross-section is off both the edge mask and the ink ``ink`` (mean below 0.5): a straight
    pair test over paper, such as the chord of a curve, has one; a stroke does not.
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    eta = np.zeros(len(pairs), np.float64)
    gap = np.zeros(len(pairs), np.float64)
    if len(pairs) == 0:
        return eta, gap
    fe = np.ascontiguousarray(p_edge, dtype=np.float32)
    fv = np.ascontiguousarray(p_vertex, dtype=np.float32)
    fi = None if ink is None else np.ascontiguousarray(ink, dtype=np.float32)
    n_w = len(_across_offsets(beta))
    pts = np.asarray(points, np.float64)
    lengths = np.hypot(*(pts[pairs[:, 1]] - pts[pairs[:, 0]]).T)
    per_pair = (np.ceil(lengths / STEP) + 1) * n_w
    bounds = np.concatenate([[0], np.cumsum(per_pair)])
    start = 0
    while start < len(pairs):
        stop = int(np.searchsorted(bounds, bounds[start] + CHUNK_SAMPLES, side="right")) - 1
        stop = max(stop, start + 1)
        chunk = pairs[start:stop]
        s = _sample(pts, chunk, beta, p_edge.shape)
        val = _gather(s, fe)
        near = (s.along_u < radii[chunk[s.owner, 0]]) | (s.along_v < radii[chunk[s.owner, 1]])
        if near.any():
            val = np.where(near, np.minimum(1.0, val + _gather(s, fv)), val)
        eta[start:stop] = _mean_per_pair(s, val, len(chunk))
        support = val if fi is None else np.maximum(val, _gather(s, fi))
        gap[start:stop] = _longest_gap(s, support, n_w, lengths[start:stop])
        start = stop
    return eta, gap


def _longest_gap(s: _Samples, support: np.ndarray, n_w: int, lengths: np.ndarray) -> np.ndarray:
    """Per pair, the longest run of cross-sections with mean support below 0.5, in px."""
    off = support.reshape(-1, n_w).mean(axis=1) < 0.5
    owner = s.owner[::n_w]
    pos = np.arange(len(off))
    first = np.concatenate([[True], owner[1:] != owner[:-1]])
    # Index of the last "on" slice (or the slice before a pair's first) up to each slice.
    anchor = np.where(~off, pos, np.where(first, pos - 1, -(1 << 40)))
    run = np.where(off, pos - np.maximum.accumulate(anchor), 0)
    # Every pair has at least two slices and owners are contiguous, so reduceat is exact.
    longest = np.maximum.reduceat(run, np.flatnonzero(first))
    n_along = np.maximum(1, s.count // n_w)
    return longest * lengths / n_along


# ---- candidates -----------------------------------------------------------------------------


def all_pairs(n: int) -> np.ndarray:
    i, j = np.triu_indices(n, k=1)
    return np.stack([i, j], axis=1).astype(np.int64)


def near_pairs(points: np.ndarray, radii: np.ndarray, slack: float) -> set[tuple[int, int]]:
    """Island pairs whose islands (nearly) touch: centre distance ≤ r_u + r_v + slack."""
    if len(points) < 2:
        return set()
    reach = 2 * float(np.max(radii, initial=0.0)) + slack
    out = set()
    for a, b in cKDTree(np.asarray(points, np.float64)).query_pairs(reach):
        if np.hypot(*(points[a] - points[b])) <= radii[a] + radii[b] + slack:
            out.add((min(a, b), max(a, b)))
    return out


def blocked_pairs(points: np.ndarray, pairs: np.ndarray, rho: float) -> np.ndarray:
    """True where a third vertex lies within ``rho`` of the pair's segment (not near its ends)."""
    out = np.zeros(len(pairs), bool)
    if len(pairs) == 0 or len(points) < 3:
        return out
    pts = np.asarray(points, np.float64)
    tree = cKDTree(pts)
    p, q = pts[pairs[:, 0]], pts[pairs[:, 1]]
    mid = (p + q) / 2
    half = np.hypot(*(q - p).T) / 2
    near = tree.query_ball_point(mid, half + rho)
    for k, cand in enumerate(near):
        cand = [c for c in cand if c != pairs[k, 0] and c != pairs[k, 1]]
        if not cand:
            continue
        c = pts[cand]
        d = q[k] - p[k]
        ll = float(d @ d)
        if ll < 1e-12:
            continue
        t = ((c - p[k]) @ d) / ll
        foot = p[k] + np.clip(t, 0, 1)[:, None] * d
        dist = np.hypot(*(c - foot).T)
        out[k] = bool(np.any((dist < rho) & (t > 0) & (t < 1)))
    return out


def drop_spurs(
    points: np.ndarray, edges: list[tuple[int, int]], min_length: float
) -> list[tuple[int, int]]:
    """Remove the stroke ends that hang off a junction by less than ``min_length`` along
    their chain: where three strokes meet, their inks bulge out of the junction, and the
    trace can run a bulge shorter than a pen width out to an end of its own."""
    pts = np.asarray(points, np.float64)
    adj = _adjacency(edges)
    removed: set[tuple[int, int]] = set()
    for start in [v for v, nb in adj.items() if len(nb) == 1]:
        chain, prev, cur, length = [], -1, start, 0.0
        while True:
            nxt = [v for v in adj[cur] if v != prev]
            if not nxt:
                break
            length += float(np.hypot(*(pts[nxt[0]] - pts[cur])))
            chain.append((min(cur, nxt[0]), max(cur, nxt[0])))
            prev, cur = cur, nxt[0]
            if len(adj[cur]) != 2 or length >= min_length:
                break
        if len(adj[cur]) >= 3 and length < min_length:
            removed.update(chain)
    return [e for e in edges if (min(e), max(e)) not in removed] if removed else edges


def join_close_ends(
    points: np.ndarray, edges: list[tuple[int, int]], reach: float
) -> list[tuple[int, int]]:
    """Join stroke ends closer than ``reach`` px, nearest pairs first, each end once.

    The labels count two stroke ends whose inks touch (within a pen width and the
    anti-aliasing margin) as one vertex: two strokes drawn to meet rarely meet exactly. The
    trace sees a gap there, and in faint pencil it breaks one stroke into pieces where the
    ink fades for a pixel or two. (The graph stage asks for 2 pens + 2 px: thinning stops
    each free trace end about pen/2 short of its ink's end.)"""
    adj = _adjacency(edges)
    ends = np.array([v for v, nb in adj.items() if len(nb) == 1], np.int64)
    if len(ends) < 2:
        return edges
    pts = np.asarray(points, np.float64)[ends]
    pairs = sorted(
        cKDTree(pts).query_pairs(reach), key=lambda ab: float(np.hypot(*(pts[ab[0]] - pts[ab[1]])))
    )
    used: set[int] = set()
    joined = []
    for a, b in pairs:
        u, v = int(ends[a]), int(ends[b])
        if u in used or v in used or v in adj[u]:
            continue
        used.update((u, v))
        joined.append((min(u, v), max(u, v)))
    return sorted(set(edges) | set(joined)) if joined else edges


def _adjacency(edges: list[tuple[int, int]]) -> dict[int, set[int]]:
    adj: dict[int, set[int]] = {}
    for a, b in edges:
        adj.setdefault(a, set()).add(b)
        adj.setdefault(b, set()).add(a)
    return adj


def _edge_list(adj: dict[int, set[int]]) -> list[tuple[int, int]]:
    return sorted({(min(a, b), max(a, b)) for a, nb in adj.items() for b in nb if a != b})


def _walk(
    pts: np.ndarray, adj: dict[int, set[int]], start: int, first: int, limit: float, stop: int
) -> tuple[list[int], float]:
    """The chain from ``start`` through ``first``, up to ``limit`` px or the first vertex that
    is no plain chain vertex (degree other than 2, or an island: index below ``stop``)."""
    path, prev, cur, length = [start], start, first, 0.0
    while True:
        length += float(np.hypot(*(pts[cur] - pts[prev])))
        path.append(cur)
        if length >= limit or len(adj[cur]) != 2 or cur < stop:
            return path, length
        prev, cur = cur, next(x for x in adj[cur] if x != prev)


def _arc_lengths(q: np.ndarray) -> np.ndarray:
    """Distance along a polyline (K, 2) to each of its points."""
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(q, axis=0).T))])


def _along(pts: np.ndarray, path: list[int], s: float) -> np.ndarray:
    """The point ``s`` px along a polyline of vertices (its end if it is shorter)."""
    q = pts[path]
    cum = _arc_lengths(q)
    s = min(s, float(cum[-1]))
    return np.array([np.interp(s, cum, q[:, 0]), np.interp(s, cum, q[:, 1])])


def _hand_over(adj: dict[int, set[int]], path: list[int], v: int) -> None:
    """Drop the edges along ``path`` (from ``v`` to a fork at its end) and give the fork's
    other edges to ``v``: the merged stretch of ink between them goes."""
    fork = path[-1]
    for a, b in zip(path[:-1], path[1:], strict=True):
        adj[a].discard(b)
        adj[b].discard(a)
    for x in list(adj[fork]):
        adj[x].discard(fork)
        adj[x].add(v)
        adj[v].add(x)
    adj[fork] = set()


def join_hidden_junctions(
    points: np.ndarray,
    edges: list[tuple[int, int]],
    n_islands: int,
    max_gap: float,
    max_turn: float = 35.0,
) -> list[tuple[int, int]]:
    """Give a junction back to the vertex island that marked it.

    Where a stroke leaves another at a shallow angle (or retraces it for a while), their inks
    run as one line past the junction, so the trace forks only where they part, up to many
    pen widths on. The segmenter may still mark the junction (an island), which the graph then
    runs straight through with degree 2. An island of degree 2 that is no corner (its two
    edges turn by less than ``max_turn`` degrees: a corner is why an island has degree 2)
    with a traced fork (no island) along its chain within ``max_gap`` px takes the fork's
    branches, and the merged stretch between them goes."""
    pts = np.asarray(points, np.float64)
    adj = _adjacency(edges)
    cos_max = np.cos(np.radians(180.0 - max_turn))
    changed = False
    for v in range(n_islands):
        nb = sorted(adj.get(v, ()))
        if len(nb) != 2:
            continue
        d0, d1 = pts[nb[0]] - pts[v], pts[nb[1]] - pts[v]
        if float(d0 @ d1) > cos_max * float(np.hypot(*d0) * np.hypot(*d1)):
            continue  # a corner
        best: tuple[float, list[int]] | None = None
        for first in nb:
            path, length = _walk(pts, adj, v, first, max_gap, n_islands)
            end = path[-1]
            is_fork = end >= n_islands and len(adj[end]) >= 3 and length <= max_gap
            if is_fork and (best is None or length < best[0]):
                best = (length, path)
        if best is None:
            continue
        _hand_over(adj, best[1], v)
        changed = True
    return _edge_list(adj) if changed else edges


# Ink this much wider than the pen along a trunk (and 2 px wider at least: pixels quantise a
# thin line's width) is two lines run as one: 1 to 2 pens wide, 1.5 on average.
MERGED_PENS = 1.3


def _merged_width(pts: np.ndarray, path: list[int], half_width: np.ndarray) -> float:
    """The ink's median width over the middle half of a vertex path, px."""
    q = pts[path]
    total = float(_arc_lengths(q)[-1])
    at = np.array([_along(pts, path, s) for s in np.linspace(0.25, 0.75, 9) * total])
    h, w = half_width.shape
    r = np.clip(np.round(at[:, 1]).astype(int), 0, h - 1)
    c = np.clip(np.round(at[:, 0]).astype(int), 0, w - 1)
    return 2.0 * float(np.median(half_width[r, c]))


def move_forks_back(
    points: np.ndarray,
    edges: list[tuple[int, int]],
    n_islands: int,
    pen: float,
    max_shift: float,
    max_angle: float = 30.0,
    ink: np.ndarray | None = None,
) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Move a traced fork whose two branches part at a shallow angle back to where the
    branches' lines meet on the trunk.

    The same merged inks as in ``join_hidden_junctions``, when no island marked the junction:
    the trace forks where the inks part. Each branch's direction is read between 1/2 and 1
    ``reach`` along it (past the bend of the skeleton at the fork); where two branches run
    within ``max_angle`` degrees of each other and the third leaves the other way, the lines
    through them meet on the trunk (within pen/2 + 2 px of it) at most ``max_shift`` px
    back; the fork moves there and the trunk's chain vertices it passes go. When the trunk
    ends there (within pen/2 + 2 px) at a stroke end or an island, the "fork" was a sharp
    corner (or a junction) whose two sides run as one ink up to it: that vertex takes both
    branches and the fork goes. A fork that an island marked stays: the segmenter saw the
    junction there."""
    pts = np.asarray(points, np.float64).copy()
    adj = _adjacency(edges)
    reach = max(4.0 * pen, 10.0)
    cos_max = np.cos(np.radians(max_angle))
    half_width = None  # of the ink: its distance transform, made when first needed
    changed = False
    for f in [v for v, nb in adj.items() if v >= n_islands and len(nb) == 3]:
        branches = [_walk(pts, adj, f, x, reach, n_islands)[0] for x in sorted(adj[f])]
        dirs, anchors = [], []
        for b in branches:
            p1 = _along(pts, b, reach / 2)
            d = _along(pts, b, reach) - p1
            n = float(np.hypot(*d))
            dirs.append(d / n if n > 1e-6 else np.zeros(2))
            anchors.append(p1)
        pairs = [(float(dirs[i] @ dirs[k]), i, k) for i in range(3) for k in range(i + 1, 3)]
        c, i, k = max(pairs)
        if c <= cos_max:
            continue
        back = -(dirs[i] + dirs[k])
        back /= max(1e-9, float(np.hypot(*back)))
        trunk, length = _walk(pts, adj, f, branches[3 - i - k][1], max_shift + reach, n_islands)
        leave = _along(pts, trunk, min(reach, 2 * pen + 4)) - pts[f]
        if not float(leave @ back) >= 0.7 * float(np.hypot(*leave)) > 0.0:
            continue  # the trunk does not leave the other way
        m = np.array([dirs[i], -dirs[k]]).T
        if abs(float(np.linalg.det(m))) < 1e-6:
            continue
        meet = anchors[i] + np.linalg.solve(m, anchors[k] - anchors[i])[0] * dirs[i]
        shift = float((meet - pts[f]) @ back)
        if not 0.0 < shift <= max_shift + pen / 2 + 2:
            continue
        apex = trunk[-1]
        ends_there = len(adj[apex]) == 1 or apex < n_islands
        if ends_there and ink is not None and half_width is None:
            half_width = cv2.distanceTransform(
                ink.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE
            )
        merged = ends_there and (
            float(np.hypot(*(meet - pts[apex]))) <= pen / 2 + 2
            or (
                half_width is not None
                and _merged_width(pts, trunk, half_width) > max(MERGED_PENS * pen, pen + 2)
            )
        )
        if merged:
            # The trunk is only the two branches' merged ink up to where they meet: a sharp
            # corner (a narrow "V"), no junction, or a junction the segmenter marked there.
            # That vertex takes both branches.
            _hand_over(adj, trunk[::-1], apex)
            changed = True
            continue
        if shift > max_shift or length <= shift + 1.0:
            continue
        new = _along(pts, trunk, shift)
        if float(np.hypot(*(new - meet))) > pen / 2 + 2:
            continue
        cut = int(
            np.searchsorted(_arc_lengths(pts[trunk]), shift, side="right")
        )  # trunk[cut] lies beyond it
        for a, b in zip(trunk[:cut], trunk[1 : cut + 1], strict=True):
            adj[a].discard(b)
            adj[b].discard(a)
        pts[f] = new
        adj[f].add(trunk[cut])
        adj[trunk[cut]].add(f)
        changed = True
    if not changed:
        return np.asarray(points), edges
    return pts.astype(np.asarray(points).dtype), _edge_list(adj)


def drop_shortcuts(
    points: np.ndarray, edges: list[tuple[int, int]], corridor: float
) -> list[tuple[int, int]]:
    """Remove every edge that a path of shorter edges inside its corridor already covers.

    A gently curved chain u-v-...-w leaves the chord u-w inside the ink, so the chord's
    response is high too; the chord is the redundant one. Longest edges go first, so the
    chain that explains them stays. (A triangle flatter than the corridor is lost, but such a
    triangle is a blot of ink at that pen width anyway.)
    """
    if len(edges) < 2:
        return edges
    pts = np.asarray(points, np.float64)
    adj: dict[int, set[int]] = {}
    for a, b in edges:
        adj.setdefault(a, set()).add(b)
        adj.setdefault(b, set()).add(a)
    ab = np.asarray(edges, np.int64)
    lengths = np.hypot(*(pts[ab[:, 0]] - pts[ab[:, 1]]).T)
    by_length = [edges[k] for k in np.argsort(-lengths, kind="stable")]
    removed: set[tuple[int, int]] = set()
    for a, b in by_length:
        if len(adj[a]) < 2 or len(adj[b]) < 2:
            continue
        p, d = pts[a], pts[b] - pts[a]
        ll = float(d @ d)
        if ll < 1e-12:
            continue

        def inside(v: int, p: np.ndarray = p, d: np.ndarray = d, ll: float = ll) -> bool:
            t = float((pts[v] - p) @ d) / ll
            if not 0.0 < t < 1.0:
                return False
            return float(np.hypot(*(pts[v] - p - t * d))) < corridor

        # Breadth-first search from a to b through vertices inside the corridor.
        seen, frontier, found = {a}, [a], False
        while frontier and not found:
            nxt = []
            for u in frontier:
                for v in adj[u]:
                    if (u, v) in ((a, b), (b, a)) or v in seen:
                        continue
                    if v == b:
                        found = True
                        break
                    if inside(v):
                        seen.add(v)
                        nxt.append(v)
                if found:
                    break
            frontier = nxt
        if found:
            removed.add((a, b))
            adj[a].discard(b)
            adj[b].discard(a)
    return [e for e in edges if e not in removed]


# ---- inference ------------------------------------------------------------------------------


def render_graph(
    points: np.ndarray, edges: list[tuple[int, int]], shape: tuple[int, int], pen_width: float
) -> np.ndarray:
    """Î: the graph drawn with OpenCV at the pen width (float32 H x W, 1 = ink)."""
    img = np.zeros(shape, np.uint8)
    if edges:
        thickness = max(1, int(round(pen_width - 1)))  # cv2 draws about thickness + 1 px wide
        shift = 4  # sub-pixel end points
        ends = np.asarray(points, np.float64)[np.asarray(edges, np.int64)]  # (E, 2, 2)
        fixed = np.round(ends * (1 << shift)).astype(np.int32)
        # One call for all segments: each two-point polyline is the cv2.line it replaces.
        cv2.polylines(img, list(fixed), False, 1, thickness, cv2.LINE_8, shift)
    return img.astype(np.float32)


def infer_edges(
    p_edge: np.ndarray,
    p_vertex: np.ndarray,
    points: np.ndarray,
    radii: np.ndarray,
    ink: np.ndarray,
    pen_width: float,
    params: EdgeParams | None = None,
    progress: Callable[[int, int], None] | None = None,
    n_islands: int | None = None,
    chain_links: set[tuple[int, int]] | None = None,
) -> EdgeResult:
    """E^(i_max) of Eqs 3.8-3.9 (or E(β, τ) of Eq. 3.6 when ``i_max`` is 0).

    ``points`` are the island vertices (the first ``n_islands``) then the chain vertices;
    ``ink`` is I, the binarised input (1 = ink); ``progress(i, i_max)`` is called per update.
    """
    prm = params or EdgeParams()
    n = len(points)
    pts = np.asarray(points, np.float64)
    shape = p_edge.shape
    if n < 2:
        return EdgeResult([], [[] for _ in range(prm.i_max + 1)])
    n_isl = n if n_islands is None else n_islands
    links = chain_links or set()
    rho = max(1.5, pen_width / 2)
    corridor = pen_width / 2 + 2.0
    # The trace cannot see a piece of ink much shorter than a pen width between two islands
    # (thinning leaves no centreline there), so "nearly touching" must reach that far.
    near = near_pairs(pts[:n_isl], radii[:n_isl], pen_width + 2.0)
    admissible = links | near
    if prm.naive:
        pairs = all_pairs(n)  # the seed's baseline: the response of every pair
    else:
        pairs = np.asarray(sorted(admissible), np.int64).reshape(-1, 2)
    n_candidates = len(pairs)
    eta, gap = edge_response(p_edge, p_vertex, pts, radii, pairs, prm.beta, ink)
    # A pair is admissible when a traced piece of the edge mask joins its two vertices
    # (consecutive along the trace) or when their islands (nearly) touch. Traced links
    # follow the ink by construction; a touching pair must not cross paper or pass over a
    # third vertex. Pairs at or below the response floor never become edges. All of this is
    # decided once, on the naive and the pruned path alike.
    is_link = np.array([(int(a), int(b)) in links for a, b in pairs], bool)
    is_near = np.array([(int(a), int(b)) in near for a, b in pairs], bool) & ~is_link
    ok_near = is_near.copy()
    if is_near.any():
        ok_near[is_near] = ~blocked_pairs(pts, pairs[is_near], rho) & (
            gap[is_near] <= max(prm.max_gap, pen_width / 2)
        )
    keep = (is_link | ok_near) & (eta > prm.eta_floor)
    pairs, eta = pairs[keep], eta[keep]
    m = len(pairs)
    tau = np.full(m, prm.tau)

    # Residual halves: sample once, skipping the discs where neighbouring edges overlap.
    # Sampling is linear, so the ink's samples are taken once and each iteration samples only
    # its rendering (residual = ink − rendering, at the same points).
    s = _sample(pts, pairs, prm.beta, shape) if m else None
    if s is not None:
        excl = np.maximum(radii, pen_width / 2) + 1.0
        ex_u, ex_v = excl[pairs[s.owner, 0]], excl[pairs[s.owner, 1]]
        inner = (s.along_u > ex_u) & (s.along_v > ex_v)
        short = np.bincount(s.owner, weights=inner, minlength=m) == 0
        inner |= short[s.owner]  # a pair shorter than its discs: use all of it for both halves
        half_u = inner & ((s.along_u <= s.along_v) | short[s.owner])
        half_v = inner & ((s.along_v <= s.along_u) | short[s.owner])
        n_u = np.maximum(np.bincount(s.owner, weights=half_u, minlength=m), 1)
        n_v = np.maximum(np.bincount(s.owner, weights=half_v, minlength=m), 1)
        ink_f = np.ascontiguousarray(ink, dtype=np.float32)
        ink_at = _gather(s, ink_f)
        # A drawn pixel is only evidence against its edge when no ink lies within a pixel of
        # it: a chord a fraction of a pixel off a thin line, or cv2's own rounding, is not.
        ink_near_at = _gather(s, cv2.dilate(ink_f, np.ones((3, 3), np.uint8)))

    def halves(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # The mean of per-sample residuals over each pair's two half-rectangles.
        return (
            np.bincount(s.owner, weights=r * half_u, minlength=m) / n_u,
            np.bincount(s.owner, weights=r * half_v, minlength=m) / n_v,
        )

    selected: dict[bytes, list[tuple[int, int]]] = {}

    def select(accept: np.ndarray) -> list[tuple[int, int]]:
        # Thresholds often move without changing which pairs pass: reuse that graph.
        key = np.packbits(accept).tobytes()
        if key not in selected:
            chosen = [(int(a), int(b)) for a, b in pairs[accept]]
            selected[key] = drop_shortcuts(pts, chosen, corridor)
        return list(selected[key])

    current = select(eta > tau)
    history = [current]
    iterations = 0
    for i in range(prm.i_max):
        if progress is not None:
            progress(i + 1, prm.i_max)
        if m == 0:
            history.append(current)
            continue
        drawn = _gather(s, render_graph(pts, current, shape, pen_width))
        fu, fv = halves(ink_near_at - drawn)  # drawn, and no ink within a pixel: false positive
        nu, nv = halves(ink_at - drawn)  # ink, and not drawn: false negative
        delta = np.where(
            np.maximum(fu, fv) < -prm.residual_margin,
            1.0,
            np.where(np.minimum(nu, nv) > prm.residual_margin, -1.0, 0.0),
        )
        new_tau = np.maximum(prm.tau_min, tau + prm.lam * delta)
        if np.array_equal(new_tau, tau):  # settled: nothing will change any more
            history.extend([current] * (prm.i_max - i))
            if progress is not None:
                progress(prm.i_max, prm.i_max)
            break
        tau = new_tau
        iterations += 1
        current = select(eta > tau)
        history.append(current)
    eta_map = {(int(a), int(b)): float(e) for (a, b), e in zip(pairs, eta, strict=True)}
    return EdgeResult(current, history, iterations, n_candidates, eta_map)


def split_corner_stubs(
    points: np.ndarray,
    edges: list[tuple[int, int]],
    n_islands: int,
    ink: np.ndarray,
    pen: float,
    max_turn: float = 150.0,
) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """A corner island whose stroke runs on past it is a junction and a stroke end.

    Where one stroke stops on another just past it (a kanji's corner, drawn as two strokes
    with the first overshooting by a pen or so), the two vertices' islands merge into one,
    and the graph has a corner there. The ink tells them apart: beyond a true corner a
    stroke's ink stops within its cap (pen/2), past an overshoot it runs on. Along each of the
    corner's two lines, continued through it, ink that runs on more than a pen and 2 px past
    the island's centre is a stub: its tip becomes a stroke end, and the island a junction.
    (An overshoot shorter than that, as at most kanji corners, stays a corner: the island's
    centre lies between the junction and the end, and a clean corner's cap reaches pen/2 + 1
    or so past it. Moving the junction onto the crossed stroke's line made the graphs worse
    on validation drawings.)"""
    pts = np.asarray(points, np.float64)
    adj = _adjacency(edges)
    h, w = ink.shape
    step = 0.5
    far = np.arange(step, pen + 16.0, step)
    new_pts: list[np.ndarray] = []
    new_edges: list[tuple[int, int]] = []
    cos_turn = np.cos(np.radians(max_turn))
    for v in range(n_islands):
        nb = sorted(adj.get(v, ()))
        if len(nb) != 2:
            continue
        u = [(pts[x] - pts[v]) / max(1e-9, float(np.hypot(*(pts[x] - pts[v])))) for x in nb]
        if float(u[0] @ u[1]) < cos_turn:
            continue  # (nearly) straight through: no corner
        best = None
        for k in (0, 1):
            d = -u[k]
            q = pts[v] + far[:, None] * d
            c, r = np.round(q[:, 0]).astype(int), np.round(q[:, 1]).astype(int)
            inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
            on = np.zeros(len(far), bool)
            on[inside] = ink[r[inside], c[inside]] > 0
            run = float(far[np.argmin(on)] - step) if not on.all() else float(far[-1])
            tip = run - pen / 2
            if tip > pen + 2 and (best is None or tip > best[0]):
                best = (tip, k)
        if best is None:
            continue
        tip, k = best
        new_pts.append(pts[v] - tip * u[k])
        new_edges.append((v, len(pts) + len(new_pts) - 1))
    if not new_pts:
        return np.asarray(points), edges
    out = np.concatenate([pts, np.asarray(new_pts)]).astype(np.asarray(points).dtype)
    return out, sorted(set(edges) | set(new_edges))
