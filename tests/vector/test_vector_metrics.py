"""The shared metric code: collapsing chains, one-to-one matching, pooled scores."""

from __future__ import annotations

import numpy as np
import pytest

from daemon.vector.metrics import Drawing, collapse, evaluate, match, pooled


def test_vector_collapse_keeps_ends_and_junctions():
    # A T whose stem has two degree-2 chain vertices: 4 key vertices, 3 chains.
    edges = [(0, 1), (1, 2), (1, 3), (3, 4), (4, 5)]
    key, chains = collapse(6, edges)
    assert key.tolist() == [0, 1, 2, 5]
    assert sorted(chains) == [(0, 1), (1, 2), (1, 5)]


def test_vector_match_is_one_to_one_within_radius():
    pred = np.array([[0.0, 0.0], [0.5, 0.0], [10.0, 10.0]])
    gt = np.array([[0.2, 0.0], [20.0, 20.0]])
    assert match(pred, gt, 3.0) == [(0, 0)] or match(pred, gt, 3.0) == [(1, 0)]


def test_vector_perfect_prediction_scores_one():
    v = np.array([[0.0, 0.0], [40.0, 0.0], [20.0, 0.0], [20.0, 30.0]])
    edges = [(0, 2), (2, 1), (2, 3)]
    curves = [v[[0, 1]], v[[2, 3]]]
    gt = Drawing(v, edges, curves, 2)
    shifted = Drawing(v + 0.5, edges, [c + 0.5 for c in curves], 2)
    m = evaluate(shifted, gt)
    assert m["junction_f1"] == m["vertex_f1"] == m["edge_f1"] == 1.0
    assert m["fscore"] == 1.0 and m["chamfer"] == pytest.approx(
        0.5, abs=0.05
    )  # perpendicular offset
    assert pooled([m, m])["edge_f1"] == 1.0
