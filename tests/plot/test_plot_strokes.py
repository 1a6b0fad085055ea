"""Stroke extraction from a graph: minimal trail counts and exact edge cover."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon.plot.strokes import GraphError, graph_to_stroke_indices, graph_to_strokes


def _edge_multiset(edges) -> Counter:
    return Counter(tuple(sorted((int(a), int(b)))) for a, b in edges)


def _cover(strokes_idx: list[list[int]]) -> Counter:
    out: Counter = Counter()
    for s in strokes_idx:
        for a, b in zip(s[:-1], s[1:], strict=True):
            out[tuple(sorted((a, b)))] += 1
    return out


def _expected_count(n: int, edges) -> int:
    # Reference count via BFS components: sum of max(1, odd/2) over components with edges.
    adj: dict[int, list[int]] = {i: [] for i in range(n)}
    deg = [0] * n
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
        deg[a] += 1
        deg[b] += 1
    seen: set[int] = set()
    total = 0
    for v in range(n):
        if v in seen or deg[v] == 0:
            continue
        comp, todo = [], [v]
        seen.add(v)
        while todo:
            u = todo.pop()
            comp.append(u)
            for w in adj[u]:
                if w not in seen:
                    seen.add(w)
                    todo.append(w)
        odd = sum(deg[u] % 2 for u in comp)
        total += max(1, odd // 2)
    return total


def _check(vertices, edges, expected: int) -> list[np.ndarray]:
    vertices = np.asarray(vertices, dtype=float)
    idx = graph_to_stroke_indices(vertices, edges)
    assert len(idx) == expected
    assert _cover(idx) == _edge_multiset(edges)
    strokes = graph_to_strokes(vertices, edges)
    assert len(strokes) == expected
    for s, i in zip(strokes, idx, strict=True):
        assert s.shape == (len(i), 2)
        assert s.dtype == np.float64
        np.testing.assert_array_equal(s, vertices[i])
    return strokes


def test_square_is_one_closed_stroke() -> None:
    v = [(0, 0), (1, 0), (1, 1), (0, 1)]
    strokes = _check(v, [(0, 1), (1, 2), (2, 3), (3, 0)], 1)
    np.testing.assert_array_equal(strokes[0][0], strokes[0][-1])
    assert len(strokes[0]) == 5


def test_star_with_five_arms_needs_three_strokes() -> None:
    # Centre degree 5 + 5 leaves = 6 odd vertices -> 3 strokes.
    v = [(0, 0)] + [(np.cos(a), np.sin(a)) for a in np.linspace(0, 2 * np.pi, 5, endpoint=False)]
    _check(v, [(0, i) for i in range(1, 6)], 3)


def test_figure_eight_is_one_stroke() -> None:
    v = [(0, 0), (-1, 1), (-2, 0), (-1, -1), (1, 1), (2, 0), (1, -1)]
    e = [(0, 1), (1, 2), (2, 3), (3, 0), (0, 4), (4, 5), (5, 6), (6, 0)]
    _check(v, e, 1)


def test_two_components() -> None:
    v = [(0, 0), (1, 0), (2, 0), (10, 10), (11, 10), (11, 11)]
    # A path (1 stroke) and a triangle (1 stroke).
    _check(v, [(0, 1), (1, 2), (3, 4), (4, 5), (5, 3)], 2)


def test_tree_with_six_leaves_needs_three_strokes() -> None:
    # Root 0 -> 1, 2; 1 -> 3, 4, 5; 2 -> 6, 7, 8  (leaves 3..8; inner vertices have degree 2/4/4).
    v = np.random.default_rng(0).random((9, 2))
    e = [(0, 1), (0, 2), (1, 3), (1, 4), (1, 5), (2, 6), (2, 7), (2, 8)]
    _check(v, e, 3)


def test_isolated_vertices_and_empty_graph_give_no_strokes() -> None:
    v = [(0, 0), (5, 5), (1, 0)]
    assert graph_to_strokes(np.asarray(v, float), []) == []
    _check(v, [(0, 2)], 1)


def test_self_loop_and_multi_edge_are_drawn() -> None:
    v = [(0, 0), (1, 0)]
    _check(v, [(0, 1), (0, 1), (1, 1)], 1)


def test_deterministic() -> None:
    rng = np.random.default_rng(3)
    v = rng.random((40, 2))
    e = [tuple(rng.integers(0, 40, 2)) for _ in range(80)]
    a = graph_to_strokes(v, e)
    b = graph_to_strokes(v.copy(), list(e))
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


@settings(max_examples=60, deadline=None)
@given(
    st.integers(1, 25).flatmap(
        lambda n: st.tuples(
            st.just(n),
            st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=60),
        )
    )
)
def test_random_graphs_are_minimal_and_exact(case) -> None:
    n, edges = case
    v = np.arange(2 * n, dtype=float).reshape(n, 2)
    _check(v, edges, _expected_count(n, edges))


def test_large_grid_is_linear_time_and_minimal() -> None:
    side = 120
    ids = np.arange(side * side).reshape(side, side)
    e = [(int(a), int(b)) for a, b in zip(ids[:, :-1].ravel(), ids[:, 1:].ravel(), strict=True)]
    e += [(int(a), int(b)) for a, b in zip(ids[:-1].ravel(), ids[1:].ravel(), strict=True)]
    ys, xs = np.divmod(np.arange(side * side), side)
    v = np.stack([xs, ys], 1).astype(float)
    # Odd vertices: the non-corner border vertices, 4 * (side - 2).
    assert len(graph_to_stroke_indices(v, e)) == 2 * (side - 2)


@pytest.mark.parametrize(
    ("vertices", "edges", "message"),
    [
        (np.zeros((3, 3)), [(0, 1)], "(N, 2)"),
        ([(0, 0), (np.nan, 1)], [(0, 1)], "NaN"),
        ([(0, 0), (1, 1)], [(0, 2)], "outside"),
        ([(0, 0), (1, 1)], [(0, 1, 1)], "pairs"),
        ([(0, 0), (1, 1)], [(0, 0.5)], "integer"),
        ([(0, 0), (1, 1)], [(-1, 0)], "outside"),
    ],
)
def test_bad_graphs_raise_clear_errors(vertices, edges, message) -> None:
    with pytest.raises(GraphError, match=message):
        graph_to_strokes(np.asarray(vertices, dtype=float), edges)
