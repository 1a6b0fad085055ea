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
* Over a data set (``pooled``), F1 scores come from the summed counts of all drawings and the
  strokes ratio from the summed strokes; the curve scores are averaged per drawing.
* Hidden vertices (a diagnostic, not a score): a true key vertex is *hidden* when the raster
  cannot show it, because strokes overlap there. Its visible degree, the number of ink runs
  a circle around it crosses, disagrees with its graph degree at both a close and a wider
  radius: a junction where one stroke runs along another (at most 2 runs), or a stroke end
  that lies on other ink (2 or more). Given the hidden flags, ``evaluate`` also counts the
  key-vertex recall on the visible and on the hidden vertices apart.
* False junctions at touching inks (a diagnostic, the mirror image): given the pen width,
  ``evaluate`` also counts the predicted junctions that match no true one, and among them
  those where the drawn strokes pass twice or more within the ink's reach (pen/2 + 3 px) with
  no true junction within 2 x ``radius``: a stroke that stops just short of another, or
  passes it closer than the pen is wide. The raster shows a junction there; the pen-path
  truth has none.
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


def visible_degree(ink: np.ndarray, point: np.ndarray, radius: float) -> int:
    """How many separate ink runs a circle of ``radius`` around ``point`` crosses.

    A circle wholly on ink (a blot bigger than the circle) counts as a high degree (99)."""
    h, w = ink.shape
    n = max(32, int(4 * np.pi * radius))  # samples about 0.5 px apart
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    xs = np.clip(np.round(point[0] + radius * np.cos(t)).astype(np.int64), 0, w - 1)
    ys = np.clip(np.round(point[1] + radius * np.sin(t)).astype(np.int64), 0, h - 1)
    on = ink[ys, xs] > 0
    if on.all():
        return 99
    return int(np.count_nonzero(on & ~np.roll(on, 1)))


def hidden_key_vertices(gt: Drawing, ink: np.ndarray, pen: float) -> np.ndarray:
    """Per key vertex of ``gt`` (in ``collapse`` order): True where the raster hides it."""
    key, _ = collapse(len(gt.vertices), gt.edges)
    deg = degrees(len(gt.vertices), gt.edges)
    out = np.zeros(len(key), bool)
    for i, k in enumerate(key):
        p = np.asarray(gt.vertices[k], np.float64)
        near, far = (visible_degree(ink, p, r) for r in (pen / 2 + 4, pen + 8))
        if deg[k] >= 3:
            out[i] = max(near, far) <= 2
        elif deg[k] == 1:
            out[i] = min(near, far) >= 2
    return out


def stroke_passes(samples: list[np.ndarray], point: np.ndarray, reach: float) -> int:
    """How many times curves (each ``resample``d) pass within ``reach`` of ``point``: once per
    curve and visit (a curve that leaves and comes back after more than 2 x ``reach`` px
    counts again)."""
    n = 0
    for q in samples:
        near = np.flatnonzero(np.hypot(*(q - point).T) <= reach)
        if len(near):
            n += 1 + int(np.count_nonzero(np.diff(near) > 4 * reach))  # samples are 0.5 px apart
    return n


def evaluate(
    pred: Drawing,
    gt: Drawing,
    radius: float = 3.0,
    hidden: np.ndarray | None = None,
    pen: float | None = None,
) -> dict[str, float]:
    """Scores of one drawing; ``hidden`` (from ``hidden_key_vertices``) adds the split recall,
    ``pen`` the false junctions at touching inks."""
    pv, gv = np.asarray(pred.vertices, np.float64), np.asarray(gt.vertices, np.float64)
    pkey, pchains = collapse(len(pv), pred.edges)
    gkey, gchains = collapse(len(gv), gt.edges)
    pdeg, gdeg = degrees(len(pv), pred.edges), degrees(len(gv), gt.edges)

    pj, gj = pkey[pdeg[pkey] >= 3], gkey[gdeg[gkey] >= 3]
    j_pairs = match(pv[pj], gv[gj], radius)
    j_tp = len(j_pairs)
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
        # Counts, for pooling F1 over a data set (a drawing without junctions then neither
        # helps nor hurts the junction score).
        "counts": {
            "junction": (j_tp, len(pj), len(gj)),
            "vertex": (len(pairs), len(pkey), len(gkey)),
            "edge": (e_tp, len(pchains), len(gchains)),
            "strokes": (pred.strokes, gt.strokes),
        },
    }
    if pen is not None:
        matched = {i for i, _ in j_pairs}
        false = [k for n, k in enumerate(pj) if n not in matched]
        samples = [resample([c]) for c in gt.curves] if false else []  # once per drawing
        touching = sum(
            1
            for k in false
            if (len(gj) == 0 or np.hypot(*(gv[gj] - pv[k]).T).min() > 2 * radius)
            and stroke_passes(samples, pv[k], pen / 2 + 3) >= 2
        )
        out["counts"]["false_junction"] = (len(false), touching)
    if hidden is not None:
        found = np.zeros(len(gkey), bool)
        found[[j for _, j in pairs]] = True
        for name, sel in (("visible", ~hidden), ("hidden", hidden)):
            out["counts"][name] = (int(np.count_nonzero(found & sel)), int(np.count_nonzero(sel)))
    return out


def pooled(scores: list[dict]) -> dict[str, float]:
    """Data-set scores: F1 from summed counts, curve scores averaged, strokes summed."""
    out = {}
    for kind in ("junction", "vertex", "edge"):
        tp, npred, ngt = (sum(s["counts"][kind][k] for s in scores) for k in range(3))
        out[f"{kind}_f1"] = f1(tp, npred, ngt)[2]
    out["fscore"] = float(np.mean([s["fscore"] for s in scores]))
    out["chamfer"] = float(np.mean([s["chamfer"] for s in scores]))
    emitted, drawn = (sum(s["counts"]["strokes"][k] for s in scores) for k in range(2))
    out["strokes_ratio"] = emitted / max(1, drawn)
    if scores and all("false_junction" in s["counts"] for s in scores):
        false, touching = (sum(s["counts"]["false_junction"][k] for s in scores) for k in range(2))
        out["false_junctions"], out["touching_false_junctions"] = false, touching
    for name in ("visible", "hidden"):
        if all(name in s["counts"] for s in scores) and scores:
            found, total = (sum(s["counts"][name][k] for s in scores) for k in range(2))
            out[f"{name}_recall"] = found / total if total else float("nan")
            out[f"{name}_count"] = total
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


# ---- gap statistics (thesis Eq. 3.7, Fig. 3.4) ----------------------------------------------


def sample_gap(sample, beta: float) -> tuple[float, float] | None:  # noqa: ANN001 - LineSample
    """(τ̂(β), γ̂(β)) of one drawing from its ground-truth masks, or None without edges.

    τ̂ is the m-th largest η over all vertex pairs (m = number of edges); γ̂ = τ̂ minus the
    mean η over all pairs (Eq. 3.7). Vertex discs count near the pair's ends, as in Eq. 3.5.
    """
    from daemon.vector.edges import all_pairs, edge_response

    n, m = len(sample.vertices), len(sample.edges)
    if m == 0 or n < 2:
        return None
    lab = sample.labels
    p_edge, p_vertex = (lab == 1).astype(np.float32), (lab == 2).astype(np.float32)
    # The label generator's disc radius; "mid" vertices on loops have no disc.
    radii = np.array([0.0 if k == "mid" else 0.5 * sample.pen_width + 2.0 for k in sample.kinds])
    if len(radii) != n:
        radii = np.full(n, 0.5 * sample.pen_width + 2.0)
    eta, _ = edge_response(p_edge, p_vertex, sample.vertices, radii, all_pairs(n), beta)
    ordered = np.sort(eta)[::-1]
    tau_hat = float(ordered[min(m, len(ordered)) - 1])
    return tau_hat, tau_hat - float(eta.mean())


def gap_statistics(
    count: int, betas: list[float], size: int = 256, progress: bool = False
) -> dict[float, tuple[np.ndarray, np.ndarray]]:
    """τ̂(β) and γ̂(β) over ``count`` held-out drawings (the sources taken in turn)."""
    from tqdm import tqdm

    from training.lines.sample import SOURCES, make_sample

    out: dict[float, tuple[list[float], list[float]]] = {b: ([], []) for b in betas}
    for k in tqdm(range(count), unit="drawing", disable=not progress):
        sample = make_sample(SOURCES[k % len(SOURCES)], "test", k // len(SOURCES), size=size)
        for b in betas:
            g = sample_gap(sample, b)
            if g is not None:
                out[b][0].append(g[0])
                out[b][1].append(g[1])
    return {b: (np.asarray(t), np.asarray(g)) for b, (t, g) in out.items()}


def plot_gap_histograms(stats: dict[float, tuple[np.ndarray, np.ndarray]], path) -> object:  # noqa: ANN001
    """Fig. 3.4: log-scale histograms of τ̂(β) and γ̂(β)."""
    import matplotlib

    matplotlib.use("Agg")
    from pathlib import Path

    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    bins = np.linspace(-0.2, 1.0, 49)
    for beta, (tau_hat, gamma_hat) in stats.items():
        axes[0].hist(tau_hat, bins=bins, histtype="step", lw=1.5, label=f"β = {beta:g}")
        axes[1].hist(gamma_hat, bins=bins, histtype="step", lw=1.5, label=f"β = {beta:g}")
    for ax, name in zip(axes, ("threshold τ̂(β)", "gap γ̂(β)"), strict=True):
        ax.set_yscale("log")
        ax.set_xlabel(name)
        ax.set_ylabel("drawings")
        ax.axvline(0, color="0.6", lw=0.8)
        ax.legend(frameon=False)
    n = len(next(iter(stats.values()))[0]) if stats else 0
    fig.suptitle(f"Eq. 3.7 on {n} held-out drawings (ground-truth masks)")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
