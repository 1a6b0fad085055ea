"""Graph -> strokes: cover every edge of a drawing graph with the fewest pen-down polylines.

A connected component with ``o`` odd-degree vertices needs ``max(1, o / 2)`` trails (each trail
end is an odd vertex, except for a closed circuit).  We reach that bound in O(|V| + |E|): pair
the odd vertices of each component with virtual edges, walk an Euler circuit with Hierholzer's
algorithm, and cut the circuit at the virtual edges.  The seed's walk was O(|E||V|) and not
minimal.

Edges form a multigraph: a repeated pair is drawn twice and a self-loop ``(i, i)`` is a
zero-length segment on its vertex.  Vertices without edges produce no stroke.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class GraphError(ValueError):
    """The graph given to stroke extraction is malformed (the message says how)."""


def _check_graph(
    vertices: np.ndarray, edges: Sequence[tuple[int, int]] | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    verts = np.asarray(vertices, dtype=np.float64)
    if verts.ndim != 2 or verts.shape[1] != 2:
        raise GraphError(f"vertices must be an (N, 2) array of (x, y); got shape {verts.shape}")
    if verts.size and not np.all(np.isfinite(verts)):
        bad = int(np.flatnonzero(~np.isfinite(verts).all(axis=1))[0])
        raise GraphError(f"vertex {bad} has a NaN or infinite coordinate: {verts[bad].tolist()}")
    try:
        raw = np.asarray(edges, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GraphError(f"edges must be a list of [i, j] vertex index pairs ({exc})") from None
    if raw.size == 0:
        raw = raw.reshape(0, 2)
    if raw.ndim != 2 or raw.shape[1] != 2:
        raise GraphError(
            f"edges must be a list of [i, j] vertex index pairs; got shape {raw.shape}"
        )
    if not np.all(np.isfinite(raw)) or not np.all(raw == np.round(raw)):
        raise GraphError("edges must hold integer vertex indices")
    e = raw.astype(np.int64)
    if e.size and (e.min() < 0 or e.max() >= len(verts)):
        row = int(np.flatnonzero((e < 0).any(axis=1) | (e >= len(verts)).any(axis=1))[0])
        raise GraphError(
            f"edge {row} {e[row].tolist()} refers to a vertex outside 0..{len(verts) - 1}"
        )
    return verts, e


def _components(n: int, edges: np.ndarray) -> np.ndarray:
    """Union-find labels (root index per vertex), path-halving, iterative."""
    parent = np.arange(n)

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in edges:
        ra, rb = find(int(a)), find(int(b))
        if ra != rb:
            # Keep the smaller index as root so labels are deterministic.
            if ra < rb:
                parent[rb] = ra
            else:
                parent[ra] = rb
    return np.array([find(i) for i in range(n)], dtype=np.int64)


def graph_to_stroke_indices(
    vertices: np.ndarray, edges: Sequence[tuple[int, int]] | np.ndarray
) -> list[list[int]]:
    """Like :func:`graph_to_strokes` but returns each stroke as a list of vertex indices."""
    verts, e = _check_graph(vertices, edges)
    n, m = len(verts), len(e)
    if m == 0:
        return []
    degree = np.bincount(e.ravel(), minlength=n)
    labels = _components(n, e)

    # Virtual edges pair consecutive odd vertices (by index) inside each component.
    odd = np.flatnonzero(degree % 2 == 1)
    by_comp: dict[int, list[int]] = {}
    for v in odd:
        by_comp.setdefault(int(labels[v]), []).append(int(v))
    virtual = [(vs[i], vs[i + 1]) for vs in by_comp.values() for i in range(0, len(vs), 2)]
    all_edges = np.concatenate([e, np.asarray(virtual, dtype=np.int64).reshape(-1, 2)])
    is_virtual = np.zeros(len(all_edges), dtype=bool)
    is_virtual[m:] = True

    # CSR adjacency of the augmented (all-even) multigraph: slot -> edge id.
    ends = all_edges.ravel()
    order = np.argsort(ends, kind="stable")
    slot_edge = (order // 2).tolist()
    start = np.concatenate([[0], np.cumsum(np.bincount(ends, minlength=n))]).tolist()
    ptr = start[:-1].copy()
    used = [False] * len(all_edges)
    ea, eb = all_edges[:, 0].tolist(), all_edges[:, 1].tolist()

    strokes: list[list[int]] = []
    seen_comp: set[int] = set()
    for root in range(n):
        comp = int(labels[root])
        if degree[root] == 0 or comp in seen_comp:
            continue
        seen_comp.add(comp)
        # Iterative Hierholzer from the component's lowest vertex: (vertex, edge used to reach it).
        stack: list[tuple[int, int]] = [(root, -1)]
        circuit: list[tuple[int, int]] = []
        while stack:
            v, _ = stack[-1]
            p, end = ptr[v], start[v + 1]
            while p < end and used[slot_edge[p]]:
                p += 1
            ptr[v] = p
            if p == end:
                circuit.append(stack.pop())
                continue
            edge = slot_edge[p]
            used[edge] = True
            stack.append((eb[edge] if ea[edge] == v else ea[edge], edge))
        circuit.reverse()
        strokes.extend(_cut_at_virtual(circuit, is_virtual))
    return strokes


def _cut_at_virtual(circuit: list[tuple[int, int]], is_virtual: np.ndarray) -> list[list[int]]:
    """Split a closed Euler circuit into trails at its virtual edges."""
    verts = [v for v, _ in circuit]
    steps = [edge for _, edge in circuit[1:]]  # steps[i] joins verts[i] -> verts[i + 1]
    cuts = [i for i, edge in enumerate(steps) if is_virtual[edge]]
    if not cuts:
        return [verts]
    k = len(steps)
    trails: list[list[int]] = []
    # Start right after the first virtual edge and walk once around the cycle.
    first = cuts[0]
    current = [verts[(first + 1) % k]]
    for offset in range(1, k + 1):
        i = (first + offset) % k
        if is_virtual[steps[i]]:
            trails.append(current)
            current = [verts[(i + 1) % k]]
        else:
            current.append(verts[(i + 1) % k])
    return trails


def graph_to_strokes(
    vertices: np.ndarray, edges: Sequence[tuple[int, int]] | np.ndarray
) -> list[np.ndarray]:
    """Cover every edge exactly once with the minimum number of polylines.

    ``vertices`` is an (N, 2) float array (x = column, y = row); ``edges`` is a sequence of
    vertex index pairs.  Returns one (K, 2) float64 array per stroke, K >= 2.  Each connected
    component yields ``max(1, odd-degree vertices / 2)`` strokes; isolated vertices yield none.
    The result is deterministic for a given input.  Raises :class:`GraphError` (a ValueError)
    on malformed input.
    """
    verts = np.asarray(vertices, dtype=np.float64)
    return [verts[idx].copy() for idx in map(np.asarray, graph_to_stroke_indices(verts, edges))]
