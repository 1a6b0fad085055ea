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

import math
import time
from collections import deque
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
    time_limit: float = 0.5  # seconds of local search per layer (caps huge inputs)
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


class _Tour:
    """The endpoint tour: home, (in, out) of each stroke in drawing order, home.

    Pen-up edges join positions (2j, 2j + 1).  Cutting two of them and reversing the run in
    between reverses those strokes' order *and* direction, so stroke reversal comes free with
    2-opt.  Candidate moves come from each endpoint's k nearest endpoints (near-linear passes),
    and a queue of endpoints whose pen-up edge changed ("don't-look bits") drives the search.
    """

    def __init__(self, a: np.ndarray, b: np.ndarray, home: np.ndarray, order, flip, k: int):
        n = len(a)
        pts = np.concatenate([home[None], np.stack([a, b], axis=1).reshape(-1, 2), home[None]])
        self.X, self.Y = pts[:, 0].tolist(), pts[:, 1].tolist()
        kk = min(k + 1, len(pts))
        dist, idx = cKDTree(pts).query(pts, k=kk)
        self.nbrs, self.nd = idx[:, 1:].tolist(), dist[:, 1:].tolist()
        T = [0]
        for s, f in zip(order.tolist(), flip.tolist(), strict=True):
            T += [2 + 2 * s, 1 + 2 * s] if f else [1 + 2 * s, 2 + 2 * s]
        T.append(2 * n + 1)
        self.T = T
        self.m = len(T)
        self.n = n
        self.pos = [0] * self.m
        self._reindex(0, self.m - 1)
        self.gain = 0.0  # total length removed by moves so far

    def _reindex(self, lo: int, hi: int) -> None:
        T, pos = self.T, self.pos
        for i in range(lo, hi + 1):
            pos[T[i]] = i

    def d(self, u: int, v: int) -> float:
        return math.hypot(self.X[u] - self.X[v], self.Y[u] - self.Y[v])

    def cost(self) -> float:
        T, d = self.T, self.d
        return sum(d(T[x], T[x + 1]) for x in range(0, self.m - 1, 2))

    def two_opt(self, x: int) -> list[int]:
        """Improve the pen-up edge at x by a 2-opt move; returns the endpoints touched.

        A gaining move needs d(u, c) < d(u, v) or d(v, w) < d(u, v), so each sorted
        neighbour list is scanned only up to d(u, v) (exact neighbour-list pruning)."""
        T, pos, m, X, Y, hyp = self.T, self.pos, self.m, self.X, self.Y, math.hypot
        u, v = T[x], T[x + 1]
        duv = hyp(X[u] - X[v], Y[u] - Y[v])
        if duv <= 1e-12:
            return []
        for c, duc in zip(self.nbrs[u], self.nd[u], strict=True):
            if duc >= duv:
                break
            y = pos[c]  # c joins u: c must be an out-end (even position)
            if y & 1 or y == x or y >= m - 1:
                continue
            w = T[y + 1]
            delta = duc + hyp(X[v] - X[w], Y[v] - Y[w]) - duv - hyp(X[c] - X[w], Y[c] - Y[w])
            if delta < -1e-9:
                self._reverse(min(x, y) + 1, max(x, y))
                self.gain -= delta
                return [u, v, c, w]
        for w, dvw in zip(self.nbrs[v], self.nd[v], strict=True):
            if dvw >= duv:
                break
            y1 = pos[w]  # w joins v: w must be an in-end (odd position)
            if not y1 & 1 or y1 - 1 == x:
                continue
            c = T[y1 - 1]
            delta = hyp(X[u] - X[c], Y[u] - Y[c]) + dvw - duv - hyp(X[c] - X[w], Y[c] - Y[w])
            if delta < -1e-9:
                self._reverse(min(x, y1 - 1) + 1, max(x, y1 - 1))
                self.gain -= delta
                return [u, v, c, w]
        return []

    def _reverse(self, lo: int, hi: int) -> None:
        self.T[lo : hi + 1] = self.T[lo : hi + 1][::-1]
        self._reindex(lo, hi)

    def or_opt(self, s0: int) -> list[int]:
        """Move the run of 1-3 strokes starting at position s0 (odd) next to a neighbour."""
        T, pos, m, X, Y, hyp = self.T, self.pos, self.m, self.X, self.Y, math.hypot
        for length in (1, 2, 3):
            e0 = s0 + 2 * length - 1
            if e0 > m - 2:
                return []
            prev, nxt, first, last = T[s0 - 1], T[e0 + 1], T[s0], T[e0]
            gain = (
                hyp(X[prev] - X[first], Y[prev] - Y[first])
                + hyp(X[last] - X[nxt], Y[last] - Y[nxt])
                - hyp(X[prev] - X[nxt], Y[prev] - Y[nxt])
            )
            if gain <= 1e-9:
                continue
            best = None
            for end in (first, last):
                for c, dc in zip(self.nbrs[end], self.nd[end], strict=True):
                    if dc >= gain:  # the new edge to c alone would eat the gain
                        break
                    y = pos[c]
                    kx = y - 1 if y & 1 else y  # the pen-up edge (kx, kx + 1) touching c
                    if kx >= m - 1 or s0 - 1 <= kx <= e0:
                        continue
                    p, q = T[kx], T[kx + 1]
                    base = hyp(X[p] - X[q], Y[p] - Y[q])
                    fwd = (
                        hyp(X[p] - X[first], Y[p] - Y[first])
                        + hyp(X[last] - X[q], Y[last] - Y[q])
                        - base
                    )
                    rev = (
                        hyp(X[p] - X[last], Y[p] - Y[last])
                        + hyp(X[first] - X[q], Y[first] - Y[q])
                        - base
                    )
                    cost, r = (fwd, False) if fwd <= rev else (rev, True)
                    if gain - cost > 1e-9 and (best is None or cost < best[0]):
                        best = (cost, kx, r, p, q)
            if best is None:
                continue
            cost, kx, r, p, q = best
            self.gain += gain - cost
            seg = T[s0 : e0 + 1]
            if r:
                seg.reverse()
            if kx < s0:
                T[kx + 1 : e0 + 1] = seg + T[kx + 1 : s0]
                self._reindex(kx + 1, e0)
            else:
                T[s0 : kx + 1] = T[e0 + 1 : kx + 1] + seg
                self._reindex(s0, kx)
            return [prev, nxt, first, last, p, q]
        return []

    def optimise(self, queue: deque, deadline: float) -> None:
        queued = [False] * self.m
        for u in queue:
            queued[u] = True
        pos = self.pos
        steps = 0
        while queue:
            steps += 1
            if steps % 256 == 0 and time.perf_counter() > deadline:
                return
            u = queue.popleft()
            queued[u] = False
            x = pos[u] - (pos[u] & 1)  # u's pen-up edge starts here
            touched = self.two_opt(x) if x < self.m - 1 else []
            if not touched:
                y = pos[u]
                s0 = y if y & 1 else y - 1  # u's stroke starts here
                if 1 <= s0 <= self.m - 3:
                    touched = self.or_opt(s0)
            for e in touched:
                for f in (e, self.T[pos[e] ^ 1] if 0 < pos[e] < self.m - 1 else e):
                    if not queued[f]:
                        queued[f] = True
                        queue.append(f)
            if touched and not queued[u]:
                queued[u] = True
                queue.append(u)

    def double_bridge(self, rng: np.random.Generator, window: int) -> list[int]:
        """A random local double-bridge kick: segments B and C between three cuts swap."""
        n = self.n
        w = min(window, n)
        start = int(rng.integers(0, n - w + 1))
        c1, c2, c3 = sorted(rng.choice(np.arange(start, start + w + 1), 3, replace=False).tolist())
        c1, c2, c3 = 2 * c1, 2 * c2, 2 * c3  # cut after pair index -> even position
        T, d = self.T, self.d
        before = d(T[c1], T[c1 + 1]) + d(T[c2], T[c2 + 1]) + d(T[c3], T[c3 + 1])
        after = d(T[c1], T[c2 + 1]) + d(T[c3], T[c1 + 1]) + d(T[c2], T[c3 + 1])
        self.gain += before - after
        T[c1 + 1 : c3 + 1] = T[c2 + 1 : c3 + 1] + T[c1 + 1 : c2 + 1]
        self._reindex(c1 + 1, c3)
        return [T[c1], T[c1 + 1], T[c3], T[c3 + 1], T[c1 + c3 - c2], T[c1 + c3 - c2 + 1]]

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        T = self.T
        order = np.array([(T[2 * j + 1] - 1) // 2 for j in range(self.n)], dtype=np.int64)
        flip = np.array([T[2 * j + 1] % 2 == 0 for j in range(self.n)], dtype=bool)
        return order, flip


def _local_search(a, b, home, order, flip, deadline: float, kicks: int | None = None, k: int = 6):
    """Local search to a 2-opt/Or-opt optimum, then iterated local search with double-bridge
    kicks (kept when they shorten the tour).  The kick count is fixed, not timed, so the same
    drawing always gives the same order; ``deadline`` only caps huge inputs."""
    tour = _Tour(a, b, home, order, flip, k)
    tour.optimise(deque(tour.T), deadline)
    n = len(a)
    if n < 8:
        return tour.result()
    rng = np.random.default_rng(0)
    kicks = min(2 * n, 1500) if kicks is None else kicks
    for _ in range(kicks):
        if time.perf_counter() > deadline:
            break
        saved, gain = tour.T.copy(), tour.gain
        touched = tour.double_bridge(rng, window=30)
        tour.optimise(deque(touched), deadline)
        if tour.gain <= gain + 1e-9:  # no shorter: undo the kick and what followed it
            tour.T, tour.gain = saved, gain
            inv = np.empty(tour.m, dtype=np.int64)
            inv[np.asarray(saved)] = np.arange(tour.m)
            tour.pos = inv.tolist()
    return tour.result()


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
    diff = nodes[:, None, :] - nodes[None, :, :]
    d = np.hypot(diff[..., 0], diff[..., 1])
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
        if method == "2opt" and n > 1 and reverse:
            deadline = time.perf_counter() + time_limit
            order, flip = _local_search(a, b, home, order, flip, deadline)
    return [
        strokes[s][::-1].copy() if f else strokes[s].copy()
        for s, f in zip(order, flip, strict=True)
    ]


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
