"""The shared metric code: collapsing chains, one-to-one matching, pooled scores, and the
hidden-vertex diagnostic."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from daemon.vector.metrics import (
    Drawing,
    collapse,
    evaluate,
    hidden_key_vertices,
    match,
    pooled,
    visible_degree,
)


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


def _ink(polylines: list[list[tuple[int, int]]], pen: int = 3) -> np.ndarray:
    img = np.zeros((100, 100), np.uint8)
    for pl in polylines:
        cv2.polylines(img, [np.array(pl, np.int32)], False, 255, pen)
    return img


def test_vector_visible_degree_counts_the_ink_runs_around_a_point():
    cross = _ink([[(10, 50), (90, 50)], [(50, 10), (50, 90)]])
    assert visible_degree(cross, np.array([50.0, 50.0]), 8) == 4
    tee = _ink([[(10, 50), (90, 50)], [(50, 50), (50, 90)]])
    assert visible_degree(tee, np.array([50.0, 50.0]), 8) == 3
    assert visible_degree(tee, np.array([30.0, 50.0]), 8) == 2  # mid-stroke
    assert visible_degree(tee, np.array([10.0, 50.0]), 8) == 1  # a stroke end
    assert visible_degree(np.full((40, 40), 255, np.uint8), np.array([20.0, 20.0]), 5) == 99


def test_vector_hidden_vertices_are_where_strokes_overlap():
    # Stroke A runs left to right; stroke B starts on A and runs along it, then turns down.
    # The truth has a junction where B leaves A and one where B starts (on A, out of sight);
    # the raster shows the first (a fork) and hides the second (one line of ink there).
    v = np.array([[10, 50], [90, 50], [30, 50], [60, 50], [60, 90]], np.float64)
    edges = [(0, 2), (2, 3), (3, 1), (2, 3), (3, 4)]  # B from 2 along A to 3, then down to 4
    gt = Drawing(v, edges, [], 2)
    ink = _ink([[(10, 50), (90, 50)], [(30, 50), (60, 50), (60, 90)]])
    key, _ = collapse(len(v), edges)
    hidden = dict(zip(key.tolist(), hidden_key_vertices(gt, ink, 3.0).tolist(), strict=True))
    assert hidden == {0: False, 1: False, 2: True, 3: False, 4: False}

    # A prediction that finds every visible key vertex: visible recall 1, hidden recall 0.
    pv = v[[0, 1, 3, 4]]
    pred = Drawing(pv, [(0, 2), (2, 1), (2, 3)], [], 2)
    m = evaluate(pred, gt, hidden=hidden_key_vertices(gt, ink, 3.0))
    agg = pooled([m])
    assert agg["visible_recall"] == 1.0 and agg["hidden_recall"] == 0.0
    assert (agg["visible_count"], agg["hidden_count"]) == (4, 1)


def test_vector_false_junctions_where_inks_touch_are_counted_apart():
    # Truth: a bar, and a stem that stops 2 px short of it (no junction in the pen path).
    v = np.array([[0.0, 0.0], [60.0, 0.0], [30.0, 2.0], [30.0, 40.0], [0.0, 80.0], [60.0, 80.0]])
    gt = Drawing(v, [(0, 1), (2, 3), (4, 5)], [v[[0, 1]], v[[2, 3]], v[[4, 5]]], 3)
    # Prediction: a T where the inks touch, and a spurious fork in the middle of the lone line.
    p = np.array(
        [[0, 0], [60, 0], [30, 0], [30, 40], [0, 80], [60, 80], [30, 80], [30, 90]], np.float64
    )
    pe = [(0, 2), (2, 1), (2, 3), (4, 6), (6, 5), (6, 7)]
    pred = Drawing(p, pe, [p[[a, b]] for a, b in pe], 3)
    m = evaluate(pred, gt, pen=4.0)
    assert m["counts"]["false_junction"] == (2, 1)
    assert "false_junction" not in evaluate(pred, gt)["counts"]  # only asked for with a pen
    agg = pooled([m, m])
    assert (agg["false_junctions"], agg["touching_false_junctions"]) == (4, 2)
