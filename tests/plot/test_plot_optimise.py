"""Stroke optimisation: dedupe, merge, simplify, ordering with reversal, min_gap bridging."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from plot_helpers import sketch

from daemon.plot.optimise import (
    OptimiseError,
    bridge_gaps,
    dedupe_segments,
    merge_strokes,
    optimise_strokes,
    order_strokes,
    pen_up_length,
    simplify,
)

HOME = np.zeros(2)


def _segments(strokes, nd: int = 6) -> Counter:
    out: Counter = Counter()
    for s in strokes:
        for a, b in zip(s[:-1], s[1:], strict=True):
            key = tuple(sorted((tuple(np.round(a, nd)), tuple(np.round(b, nd)))))
            out[key] += 1
    return out


def test_dedupe_drops_repeated_segments_in_either_direction() -> None:
    a = np.array([[0, 0], [1, 0], [2, 0]], float)
    b = np.array([[2, 0], [1, 0], [1, 1]], float)  # (2,0)-(1,0) repeats a's second segment
    out = dedupe_segments([a, b])
    assert sum(_segments(out).values()) == 3
    assert _segments(out) == _segments([a, b[1:]])


def test_merge_joins_touching_ends_with_reversal() -> None:
    a = np.array([[0, 0], [1, 0]], float)
    b = np.array([[2, 0], [1.01, 0]], float)  # ends near a's end: reversed and appended
    c = np.array([[5, 5], [6, 6]], float)
    out = merge_strokes([a, b, c], tol=0.05)
    assert len(out) == 2
    np.testing.assert_allclose(out[0][[0, -1]], [[0, 0], [2, 0]])
    assert len(merge_strokes([a, b, c], tol=0.001)) == 3


def test_simplify_keeps_corners_and_drops_collinear_points() -> None:
    line = np.array([[0, 0], [1, 0.001], [2, 0], [2, 1], [2, 2]], float)
    out = simplify([line], 0.01)[0]
    np.testing.assert_allclose(out, [[0, 0], [2, 0], [2, 2]])


def test_order_covers_everything_and_beats_input_and_greedy() -> None:
    strokes = sketch(200, seed=1)
    greedy = order_strokes(strokes, HOME, "greedy")
    best = order_strokes(strokes, HOME, "2opt")
    for out in (greedy, best):
        assert len(out) == len(strokes)
        assert _segments(out) == _segments(strokes)
    before = pen_up_length(strokes, HOME)
    assert pen_up_length(greedy, HOME) < 0.3 * before
    assert pen_up_length(best, HOME) < pen_up_length(greedy, HOME)


def test_no_reverse_keeps_stroke_directions() -> None:
    strokes = sketch(50, seed=2)
    out = order_strokes(strokes, HOME, "2opt", reverse=False)
    starts = {tuple(s[0]) for s in strokes}
    assert all(tuple(s[0]) in starts for s in out)


def test_min_gap_bridges_tiny_pen_up_moves_only() -> None:
    a = np.array([[0, 0], [1, 0]], float)
    b = np.array([[1.1, 0], [2, 0]], float)
    c = np.array([[5, 0], [6, 0]], float)
    out = bridge_gaps([a, b, c], 0.2)
    assert len(out) == 2
    assert len(out[0]) == 4


def test_pipeline_never_loses_ink() -> None:
    strokes = sketch(120, seed=3)
    out = optimise_strokes(strokes, HOME)

    # Simplification may drop near-collinear points, so compare drawn length, not segments.
    def ink(ss):
        return sum(float(np.hypot(*np.diff(s, axis=0).T).sum()) for s in ss)

    assert ink(out) == pytest.approx(ink(strokes), rel=0.02)
    assert len(out) <= len(strokes)


def test_lkh_order_when_elkai_is_installed() -> None:
    pytest.importorskip("elkai")
    strokes = sketch(40, seed=4)
    out = order_strokes(strokes, HOME, "lkh")
    assert _segments(out) == _segments(strokes)
    assert pen_up_length(out, HOME) <= pen_up_length(order_strokes(strokes, HOME, "greedy"), HOME)


def test_unknown_order_is_rejected() -> None:
    with pytest.raises(OptimiseError, match="unknown order"):
        order_strokes(sketch(3), HOME, "tsp-magic")


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 60), st.integers(0, 10_000), st.sampled_from(["greedy", "2opt"]))
def test_ordering_is_a_permutation_with_orientations(n: int, seed: int, method: str) -> None:
    strokes = sketch(n, seed=seed)
    out = order_strokes(strokes, HOME, method, time_limit=30.0)
    assert _segments(out) == _segments(strokes)
    again = order_strokes(strokes, HOME, method, time_limit=30.0)
    assert all(np.array_equal(a, b) for a, b in zip(out, again, strict=True))  # deterministic
    if method == "2opt":
        assert (
            pen_up_length(out, HOME)
            <= pen_up_length(order_strokes(strokes, HOME, "greedy"), HOME) + 1e-6
        )
