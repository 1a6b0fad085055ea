"""Stroke optimisation for pen plotters: fewer pen lifts, shorter pen-up travel.

The pipeline, per layer, in box coordinates (mm):

1. ``dedupe_segments`` drops segments drawn twice (either direction), splitting strokes there;
2. ``merge_strokes`` joins strokes whose ends meet within a tolerance (reversing as needed);
3. ``simplify`` removes points within a tolerance of the polyline (Ramer-Douglas-Peucker);
4. ``order_strokes`` orders and orients strokes for the pen-up tour from home and back:
   greedy nearest neighbour with reversal, then 2-opt and Or-opt, or LKH (elkai) if asked;
5. ``bridge_gaps`` keeps the pen down over pen-up gaps shorter than ``min_gap`` (AxiDraw's
   ``min_gap``): a lift costs two dwells, a tiny pen-down move costs nothing visible.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from daemon.plot.document import Document

ORDERS = ("none", "greedy", "2opt", "lkh")


class OptimiseError(ValueError):
    """An optimisation option cannot be honoured (e.g. LKH asked for but not installed)."""


@dataclass(frozen=True)
class OptimiseOptions:
    dedupe: bool = True
    dedupe_tolerance: float = 0.01  # mm: endpoints closer than this are the same point
    merge_tolerance: float = 0.05  # mm, vpype linemerge's default
    simplify_tolerance: float = 0.02  # mm; 0 disables
    order: str = "2opt"
    reverse: bool = True  # strokes may be drawn backwards
    min_gap: float = 0.2  # mm; 0 disables
    time_limit: float = 0.8  # seconds of local search per layer
    lkh_runs: int = 1


# ---- 1. dedupe -----------------------------------------------------------------------------


def dedupe_segments(strokes: list[np.ndarray], tol: float = 0.01) -> list[np.ndarray]:
    """Drop every segment that repeats an earlier one (same ends within ``tol``, any direction)."""
    if not strokes:
        return []
    seg_a = np.concatenate([s[:-1] for s in strokes])
    seg_b = np.concatenate([s[1:] for s in strokes])
    qa = np.round(seg_a / tol).astype(np.int64)
    qb = np.round(seg_b / tol).astype(np.int64)
    # Undirected key: the lexicographically smaller end first.
    swap = (qa[:, 0] > qb[:, 0]) | ((qa[:, 0] == qb[:, 0]) & (qa[:, 1] > qb[:, 1]))
    lo = np.where(swap[:, None], qb, qa)
    hi = np.where(swap[:, None], qa, qb)
    keys = np.concatenate([lo, hi], axis=1)
    _, first = np.unique(keys, axis=0, return_index=True)
    keep = np.zeros(len(keys), dtype=bool)
    keep[first] = True
    if keep.all():
        return [s.copy() for s in strokes]
    out: list[np.ndarray] = []
    start = 0
    for s in strokes:
        k = keep[start : start + len(s) - 1]
        start += len(s) - 1
        if k.all():
            out.append(s.copy())
            continue
        # Runs of kept segments become strokes.
        edges = np.flatnonzero(np.diff(np.concatenate([[0], k.astype(np.int8), [0]])))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            out.append(s[a : b + 1].copy())
    return out


# ---- 2. merge ------------------------------------------------------------------------------


def merge_strokes(
    strokes: list[np.ndarray], tol: float = 0.05, reverse: bool = True
) -> list[np.ndarray]:
    """Greedily chain strokes whose ends lie within ``tol`` of each other."""
    n = len(strokes)
    if n < 2 or tol <= 0:
        return [s.copy() for s in strokes]
    ends = np.empty((2 * n, 2))
    ends[0::2] = [s[0] for s in strokes]
    ends[1::2] = [s[-1] for s in strokes]
    tree = cKDTree(ends)
    used = np.zeros(n, dtype=bool)

    def take(p: np.ndarray, me: int) -> tuple[int, bool] | None:
        # Nearest unused end within tol; prefer a start (no reversal) on ties.
        best = None
        for idx in tree.query_ball_point(p, tol):
            s, is_end = divmod(idx, 2)
            if used[s] or s == me or (is_end and not reverse):
                continue
            d = float(np.hypot(*(ends[idx] - p)))
            if best is None or d < best[0] or (d == best[0] and idx < best[1]):
                best = (d, idx)
        if best is None:
            return None
        return divmod(best[1], 2)

    out: list[np.ndarray] = []
    for i in range(n):
        if used[i]:
            continue
        used[i] = True
        parts = [strokes[i]]
        # Grow forward from the tail.
        while True:
            hit = take(parts[-1][-1], i)
            if hit is None:
                break
            s, at_end = hit
            used[s] = True
            parts.append(strokes[s][::-1] if at_end else strokes[s])
        # Grow backward from the head (only if the chain is open).
        head: list[np.ndarray] = []
        while reverse:
            first = head[-1][0] if head else parts[0][0]
            if np.hypot(*(first - parts[-1][-1])) <= tol and len(parts) + len(head) > 1:
                break  # the chain closed into a loop
            hit = take(first, i)
            if hit is None:
                break
            s, at_end = hit
            used[s] = True
            head.append(strokes[s] if at_end else strokes[s][::-1])
        chain = head[::-1] + parts
        merged = [chain[0]] + [c[1:] if np.allclose(c[0], prev[-1]) else c
                               for prev, c in zip(chain[:-1], chain[1:], strict=True)]  # fmt: skip
        out.append(np.concatenate(merged))
    return out


# ---- 3. simplify ---------------------------------------------------------------------------


def _rdp_mask(p: np.ndarray, tol: float) -> np.ndarray:
    keep = np.zeros(len(p), dtype=bool)
    keep[0] = keep[-1] = True
    stack = [(0, len(p) - 1)]
    while stack:
        i, j = stack.pop()
        if j <= i + 1:
            continue
        a, b = p[i], p[j]
        seg = b - a
        inner = p[i + 1 : j]
        norm = float(np.hypot(*seg))
        if norm < 1e-12:
            d = np.hypot(inner[:, 0] - a[0], inner[:, 1] - a[1])
        else:
            d = np.abs((inner[:, 0] - a[0]) * seg[1] - (inner[:, 1] - a[1]) * seg[0]) / norm
        k = int(np.argmax(d))
        if d[k] > tol:
            m = i + 1 + k
            keep[m] = True
            stack.append((i, m))
            stack.append((m, j))
    return keep


def simplify(strokes: list[np.ndarray], tol: float = 0.02) -> list[np.ndarray]:
    if tol <= 0:
        return [s.copy() for s in strokes]
    return [s[_rdp_mask(s, tol)] if len(s) > 2 else s.copy() for s in strokes]


# ---- 4. order ------------------------------------------------------------------------------


def pen_up_length(strokes: list[np.ndarray], home: np.ndarray | None = None) -> float:
    """Pen-up travel in drawing order; with ``home``, the legs from and back to it count."""
    if not strokes:
        return 0.0
    starts = np.array([s[0] for s in strokes])
    ends = np.array([s[-1] for s in strokes])
    total = float(np.hypot(*(starts[1:] - ends[:-1]).T).sum())
    if home is not None:
        total += float(np.hypot(*(starts[0] - home))) + float(np.hypot(*(ends[-1] - home)))
    return total


def _greedy(a: np.ndarray, b: np.ndarray, home: np.ndarray, reverse: bool):
    """Nearest unused end from the current pen position; the KD-tree is rebuilt as it empties."""
    n = len(a)
    pts = np.concatenate([a, b]) if reverse else a
    ids = np.arange(len(pts))
    used = np.zeros(n, dtype=bool)
    order = np.empty(n, dtype=np.int64)
    flip = np.zeros(n, dtype=bool)
    tree = cKDTree(pts)
    live = len(pts)
    pos = home
    for step in range(n):
        if live < len(ids) // 2 and len(ids) > 64:
            alive = ~used[ids % n]
            ids = ids[alive]
            tree = cKDTree(pts[ids])
        k = min(8, len(ids))
        while True:
            d, idx = tree.query(pos, k=k)
            idx = np.atleast_1d(idx)
            cand = ids[idx[idx < len(ids)]]
            free = cand[~used[cand % n]]
            if len(free) or k >= len(ids):
                break
            k = min(len(ids), k * 4)
        pick = int(free[0])
        s = pick % n
        used[s] = True
        live -= 2 if reverse else 1
        order[step] = s
        flip[step] = pick >= n
        pos = a[s] if flip[step] else b[s]
    return order, flip


def _tour_points(a, b, order, flip, home):
    """Entry and exit points per tour position; positions 0 and n+1 are home."""
    ins = np.where(flip[:, None], b[order], a[order])
    outs = np.where(flip[:, None], a[order], b[order])
    ins = np.concatenate([home[None], ins, home[None]])
    outs = np.concatenate([home[None], outs, home[None]])
    return ins, outs


def _dist(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    d = p - q
    return np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])


def _two_opt_sweep(ins, outs, order, flip, deadline: float, reverse: bool) -> float:
    """One pass of best-improvement 2-opt per start position; reversing a run flips its strokes."""
    n = len(order)
    gained = 0.0
    for i in range(1, n + 1):
        if time.perf_counter() > deadline:
            break
        lo = i if reverse else i + 1  # without reversal a run of one cannot flip
        if lo > n:
            continue
        j = np.arange(lo, n + 1)
        base = _dist(outs[i - 1], ins[i]) + _dist(outs[j], ins[j + 1])
        new = _dist(outs[i - 1], outs[j]) + _dist(ins[i], ins[j + 1])
        gain = base - new
        k = int(np.argmax(gain))
        if gain[k] > 1e-9:
            jj = int(j[k])
            if not reverse and jj > i:
                continue  # a reversal would draw strokes backwards
            ins[i : jj + 1], outs[i : jj + 1] = outs[i : jj + 1][::-1].copy(), ins[i : jj + 1][::-1].copy()
            order[i - 1 : jj] = order[i - 1 : jj][::-1].copy()
            flip[i - 1 : jj] = ~flip[i - 1 : jj][::-1]
            gained += float(gain[k])
    return gained


def _or_opt_sweep(ins, outs, order, flip, deadline: float, reverse: bool) -> float:
    """Move runs of 1-3 strokes elsewhere in the tour (reversed if that is shorter)."""
    n = len(order)
    gained = 0.0
    for length in (1, 2, 3):
        i = 1
        while i + length - 1 <= n:
            if time.perf_counter() > deadline:
                return gained
            e = i + length - 1
            removal = (
                _dist(outs[i - 1], ins[i]) + _dist(outs[e], ins[e + 1]) - _dist(outs[i - 1], ins[e + 1])
            )
            if removal <= 1e-9:
                i += 1
                continue
            k = np.concatenate([np.arange(0, i - 1), np.arange(e + 1, n + 1)])
            if len(k) == 0:
                break
            base = _dist(outs[k], ins[k + 1])
            fwd = _dist(outs[k], ins[i]) + _dist(outs[e], ins[k + 1]) - base
            best_k, best_c, rev = int(k[np.argmin(fwd)]), float(fwd.min()), False
            if reverse:
                bwd = _dist(outs[k], outs[e]) + _dist(ins[i], ins[k + 1]) - base
                if float(bwd.min()) < best_c:
                    best_k, best_c, rev = int(k[np.argmin(bwd)]), float(bwd.min()), True
            if removal - best_c > 1e-9:
                seg = np.arange(i, e + 1)
                rest = np.concatenate([np.arange(0, i), np.arange(e + 1, n + 2)])
                cut = int(np.searchsorted(rest, best_k)) + 1  # insert after position best_k
                moved = seg[::-1] if rev else seg
                new_pos = np.concatenate([rest[:cut], moved, rest[cut:]])
                new_ins, new_outs = ins[new_pos].copy(), outs[new_pos].copy()
                if rev:
                    lo = cut
                    hi = cut + length
                    new_ins[lo:hi], new_outs[lo:hi] = outs[moved].copy(), ins[moved].copy()
                ins[:], outs[:] = new_ins, new_outs
                inner = new_pos[1:-1] - 1
                f = flip[inner].copy()
                if rev:
                    f[cut - 1 : cut - 1 + length] = ~f[cut - 1 : cut - 1 + length]
                order[:], flip[:] = order[inner].copy(), f
                gained += removal - best_c
            else:
                i += 1
    return gained


def _lkh(a: np.ndarray, b: np.ndarray, home: np.ndarray, runs: int):
    """Exact-formulation LKH: nodes = home + both ends of each stroke, stroke edges forced."""
    try:
        import elkai
    except ImportError:
        raise OptimiseError(
            "the LKH order needs the elkai package (pip install 'elkai==2.0.1'); "
            "use --order 2opt instead"
        ) from None
    n = len(a)
    nodes = np.concatenate([home[None], np.stack([a, b], axis=1).reshape(-1, 2)])
    d = _dist(nodes[:, None, :], nodes[None, :, :])
    maxd = max(float(d.max()), 1e-9)
    scale = 1e5 / maxd
    big = int(min(2e8, (n + 2) * 1e5))
    cost = np.rint(d * scale).astype(np.int64) + big
    s = np.arange(n)
    cost[1 + 2 * s, 2 + 2 * s] = 0
    cost[2 + 2 * s, 1 + 2 * s] = 0
    np.fill_diagonal(cost, 0)
    tour = elkai.DistanceMatrix(cost.tolist()).solve_tsp(runs=runs)
    tour = tour[:-1] if tour[-1] == tour[0] else tour
    start = tour.index(0)
    tour = tour[start + 1 :] + tour[:start]
    order, flip = np.empty(n, dtype=np.int64), np.zeros(n, dtype=bool)
    for k in range(n):
        u, v = tour[2 * k], tour[2 * k + 1]
        if (u - 1) // 2 != (v - 1) // 2:
            raise OptimiseError("LKH returned a tour that splits a stroke; use --order 2opt")
        order[k] = (u - 1) // 2
        flip[k] = (u - 1) % 2 == 1
    return order, flip


def order_strokes(
    strokes: list[np.ndarray],
    home: np.ndarray | None = None,
    method: str = "2opt",
    reverse: bool = True,
    time_limit: float = 0.8,
    lkh_runs: int = 1,
) -> list[np.ndarray]:
    """Order (and, with ``reverse``, orient) strokes for a short pen-up tour home -> home."""
    if method not in ORDERS:
        raise OptimiseError(f"unknown order {method!r}; choose one of {list(ORDERS)}")
    n = len(strokes)
    if n == 0 or method == "none":
        return [s.copy() for s in strokes]
    home = np.zeros(2) if home is None else np.asarray(home, dtype=np.float64)
    a = np.array([s[0] for s in strokes])
    b = np.array([s[-1] for s in strokes])
    if method == "lkh":
        order, flip = _lkh(a, b, home, lkh_runs)
    else:
        order, flip = _greedy(a, b, home, reverse)
        if method == "2opt" and n > 1:
            deadline = time.perf_counter() + time_limit
            ins, outs = _tour_points(a, b, order, flip, home)
            while time.perf_counter() < deadline:
                g = _two_opt_sweep(ins, outs, order, flip, deadline, reverse)
                g += _or_opt_sweep(ins, outs, order, flip, deadline, reverse)
                if g <= 1e-6:
                    break
    return [strokes[s][::-1].copy() if f else strokes[s].copy() for s, f in zip(order, flip, strict=True)]


# ---- 5. bridge -----------------------------------------------------------------------------


def bridge_gaps(strokes: list[np.ndarray], min_gap: float) -> list[np.ndarray]:
    """Join consecutive strokes whose pen-up gap is shorter than ``min_gap`` with a pen-down move."""
    if min_gap <= 0 or len(strokes) < 2:
        return strokes
    out = [strokes[0]]
    for s in strokes[1:]:
        gap = float(np.hypot(*(s[0] - out[-1][-1])))
        if gap < min_gap:
            out[-1] = np.concatenate([out[-1], s[1:] if gap < 1e-9 else s])
        else:
            out.append(s)
    return out


# ---- the pipeline --------------------------------------------------------------------------


def optimise_strokes(
    strokes: list[np.ndarray], home: np.ndarray, opts: OptimiseOptions = OptimiseOptions()
) -> list[np.ndarray]:
    if opts.order not in ORDERS:
        raise OptimiseError(f"unknown order {opts.order!r}; choose one of {list(ORDERS)}")
    s = strokes
    if opts.dedupe:
        s = dedupe_segments(s, opts.dedupe_tolerance)
    if opts.merge_tolerance > 0:
        s = merge_strokes(s, opts.merge_tolerance, opts.reverse)
    s = simplify(s, opts.simplify_tolerance)
    s = order_strokes(s, home, opts.order, opts.reverse, opts.time_limit, opts.lkh_runs)
    return bridge_gaps(s, opts.min_gap)


def optimise_document(
    doc: Document, home: np.ndarray, opts: OptimiseOptions = OptimiseOptions()
) -> Document:
    """Each layer is optimised on its own, as a tour from ``home`` and back (pen changes)."""
    return doc.map_strokes(lambda strokes: optimise_strokes(strokes, home, opts))
