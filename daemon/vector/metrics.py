"""How well a vectorisation matches ground truth: one metric code for DHI and the baselines.

* Graphs are compared after collapsing degree-2 chains: the key vertices are those of degree
  other than 2 (stroke ends, junctions, lone dots), and each chain of degree-2 vertices
  between two key vertices is one edge. A closed loop of degree-2 vertices only has no key
  vertex; it is left to the curve metrics.
* Vertices match one-to-one within ``radius`` (3 px), by minimum total distance. Junction F1
  matches the degree ≥ 3 vertices alone; all-vertex F1 matches all key vertices.
* An edge is correct when its two ends are matched and the ground truth joins those two
  vertices (each ground-truth edge is used once: a multigraph).
* Curves are resampled every 0.5 px. The F-score at 1 px is the harmonic mean of the share of
  predicted samples within 1 px of the truth and of true samples within 1 px of the
  prediction; Chamfer is the mean of the two mean nearest distances.
* Strokes ratio: strokes emitted over strokes drawn.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree


@dataclass
class Drawing:
    vertices: np.ndarray  # (N, 2) (x, y)
    edges: list[tuple[int, int]]
    curves: list[np.ndarray]  # polylines (K, 2) of the drawn geometry
    strokes: int  # pen-down paths


def degrees(n: int, edges: list[tuple[int, int]]) -> np.ndarray:
    e = np.asarray(edges, np.int64).reshape(-1, 2)
    return np.bincount(e.ravel(), minlength=n)


def collapse(n: int, edges: list[tuple[int, int]]) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Key vertices (degree ≠ 2) and the chains joining them, as (a, b) with a ≤ b."""
    deg = degrees(n, edges)
    key = np.flatnonzero(deg != 2)
    adj: dict[int, list[tuple[int, int]]] = {}
    for k, (a, b) in enumerate(edges):
        adj.setdefault(a, []).append((b, k))
        adj.setdefault(b, []).append((a, k))
    used = [False] * len(edges)
    chains: list[tuple[int, int]] = []
    for s in key.tolist():
        for nxt, k in adj.get(s, []):
            if used[k]:
                continue
            used[k] = True
            prev, cur = s, nxt
            while deg[cur] == 2:
                step = [(v, j) for v, j in adj[cur] if not used[j]]
                if not step:
                    break
                used[step[0][1]] = True
                prev, cur = cur, step[0][0]
            del prev
            chains.append((min(s, cur), max(s, cur)))
    return key, chains


def match(pred: np.ndarray, gt: np.ndarray, radius: float) -> list[tuple[int, int]]:
    """One-to-one matches (i_pred, j_gt) within ``radius``, minimising the total distance."""
    if len(pred) == 0 or len(gt) == 0:
        return []
    d = np.hypot(*(pred[:, None, :] - gt[None, :, :]).transpose(2, 0, 1))
    cost = np.where(d <= radius, d, 1e6)
    rows, cols = linear_sum_assignment(cost)
    return [(int(i), int(j)) for i, j in zip(rows, cols, strict=True) if d[i, j] <= radius]


def f1(tp: int, n_pred: int, n_gt: int) -> tuple[float, float, float]:
    if n_pred == 0 and n_gt == 0:
        return 1.0, 1.0, 1.0
    p = tp / n_pred if n_pred else 0.0
    r = tp / n_gt if n_gt else 0.0
    return p, r, (2 * p * r / (p + r) if p + r else 0.0)


def resample(curves: list[np.ndarray], step: float = 0.5) -> np.ndarray:
    out = []
    for c in curves:
        c = np.asarray(c, np.float64).reshape(-1, 2)
        if len(c) == 1:
            out.append(c)
            continue
        seg = np.hypot(*np.diff(c, axis=0).T)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        t = np.linspace(0, s[-1], max(2, int(np.ceil(s[-1] / step)) + 1))
        out.append(np.stack([np.interp(t, s, c[:, 0]), np.interp(t, s, c[:, 1])], axis=1))
    return np.concatenate(out) if out else np.zeros((0, 2))


def curve_scores(pred: list[np.ndarray], gt: list[np.ndarray], tol: float = 1.0) -> dict:
    a, b = resample(pred), resample(gt)
    if len(a) == 0 or len(b) == 0:
        return {"fscore": 1.0 if len(a) == len(b) else 0.0, "chamfer": float("inf")}
    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    p, r = float(np.mean(da <= tol)), float(np.mean(db <= tol))
    return {
        "fscore": 2 * p * r / (p + r) if p + r else 0.0,
        "chamfer": 0.5 * (float(da.mean()) + float(db.mean())),
    }


def evaluate(pred: Drawing, gt: Drawing, radius: float = 3.0) -> dict[str, float]:
    pv, gv = np.asarray(pred.vertices, np.float64), np.asarray(gt.vertices, np.float64)
    pkey, pchains = collapse(len(pv), pred.edges)
    gkey, gchains = collapse(len(gv), gt.edges)
    pdeg, gdeg = degrees(len(pv), pred.edges), degrees(len(gv), gt.edges)

    pj, gj = pkey[pdeg[pkey] >= 3], gkey[gdeg[gkey] >= 3]
    j_tp = len(match(pv[pj], gv[gj], radius))
    pairs = match(pv[pkey], gv[gkey], radius)
    to_gt = {int(pkey[i]): int(gkey[j]) for i, j in pairs}

    remaining = Counter(gchains)
    e_tp = 0
    for a, b in pchains:
        if a in to_gt and b in to_gt:
            key = (min(to_gt[a], to_gt[b]), max(to_gt[a], to_gt[b]))
            if remaining[key] > 0:
                remaining[key] -= 1
                e_tp += 1
    out = {
        "junction_f1": f1(j_tp, len(pj), len(gj))[2],
        "vertex_f1": f1(len(pairs), len(pkey), len(gkey))[2],
        "edge_f1": f1(e_tp, len(pchains), len(gchains))[2],
        **curve_scores(pred.curves, gt.curves),
        "strokes_ratio": pred.strokes / max(1, gt.strokes),
    }
    return out


def graph_curves(vertices: np.ndarray, edges: list[tuple[int, int]]) -> list[np.ndarray]:
    v = np.asarray(vertices, np.float64)
    return [v[[a, b]] for a, b in edges]


def gt_drawing(sample) -> Drawing:  # noqa: ANN001 - a training.lines.sample.LineSample
    """The ground truth of a LineSample: its graph, its drawn strokes as curves."""
    return Drawing(
        np.asarray(sample.vertices, np.float64),
        [tuple(map(int, e)) for e in sample.edges],
        [np.asarray(s, np.float64) for s in sample.strokes],
        len(sample.strokes),
    )


def dhi_drawing(graph) -> Drawing:  # noqa: ANN001 - a daemon.vector.graph.VectorGraph
    return Drawing(
        np.asarray(graph.vertices, np.float64),
        list(graph.edges),
        graph_curves(graph.vertices, graph.edges),
        len(graph.strokes),
    )
