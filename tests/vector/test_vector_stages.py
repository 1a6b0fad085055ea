"""Vertices (Eq. 3.4), the rectangle response (Eq. 3.5) and the feedback loop (Eqs 3.8-3.9)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from vector_helpers import draw

from daemon.plot.strokes import graph_to_strokes
from daemon.vector.edges import EdgeParams, all_pairs, edge_response, infer_edges
from daemon.vector.graph import (
    VectorParams,
    binarise,
    estimate_pen_width,
    gate_masks,
    masks_from_labels,
    vectorise,
    vectorise_masks,
)
from daemon.vector.metrics import degrees, resample
from daemon.vector.vertices import find_vertices, island_radii


def disc(shape, cx, cy, r, value=1.0):
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    return np.where((xx - cx) ** 2 + (yy - cy) ** 2 <= r * r, value, 0.0).astype(np.float32)


def test_vector_centroids_of_blobs_are_subpixel():
    p = disc((64, 64), 20.0, 30.0, 4) + disc((64, 64), 45.5, 12.5, 3)
    v = find_vertices(p)
    got = sorted(map(tuple, np.round(v.points, 3)))
    assert got == [(20.0, 30.0), (45.5, 12.5)]


def test_vector_centroid_is_probability_weighted():
    p = np.zeros((32, 32), np.float32)
    p[10, 10] = 1.0
    p[10, 11] = 0.6  # above threshold, but weighs less
    p[10, 12] = 0.6
    v = find_vertices(p)
    assert len(v) == 1
    assert v.points[0, 0] == pytest.approx((10 + 0.6 * 11 + 0.6 * 12) / 2.2, abs=1e-5)
    assert v.points[0, 1] == pytest.approx(10.0)


def test_vector_close_vertices_are_split_not_merged():
    # Two discs of radius 5 whose centres are 8 px apart: one peanut-shaped island.
    p = np.maximum(disc((64, 64), 24, 32, 5), disc((64, 64), 32, 32, 5))
    v = find_vertices(p, expected_radius=5)
    assert len(v) == 2
    xs = sorted(v.points[:, 0])
    assert xs[0] == pytest.approx(24, abs=1.0) and xs[1] == pytest.approx(32, abs=1.0)
    assert np.allclose(v.points[:, 1], 32, atol=0.5)


def _bump(shape, cx, cy, r):
    """A segmenter-like vertex blob: probability 1 at the centre, falling to 0.55 at r."""
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    d = np.hypot(xx - cx, yy - cy) / r
    return np.where(d <= 1, 1.0 - 0.45 * d, 0.0).astype(np.float32)


def test_vector_three_junctions_in_one_round_island_are_split_at_their_peaks():
    # Three strokes that nearly meet: junctions about 8 px apart, the net's blobs (radius 5)
    # wider than the label discs (radius 4), one round island. Its three peaks say where
    # the junctions are.
    centres = [(30.0, 27.0), (34.25, 34.4), (25.75, 34.4)]
    p = np.max([_bump((64, 64), cx, cy, 5) for cx, cy in centres], axis=0)
    assert len(find_vertices(p, expected_radius=4, peak_split=2.0)) == 1  # no peak split
    v = find_vertices(p, expected_radius=4)
    assert len(v) == 3
    for cx, cy in centres:
        assert np.min(np.hypot(v.points[:, 0] - cx, v.points[:, 1] - cy)) < 1.0
    # A binary mask (flat probability) has no peaks: the peak split leaves it alone.
    flat = (p > 0.5).astype(np.float32)
    a, b = (
        find_vertices(flat, expected_radius=4),
        find_vertices(flat, expected_radius=4, peak_split=2.0),
    )
    assert np.array_equal(a.points, b.points)


def test_vector_faint_small_islands_are_dropped_but_small_sure_ones_kept():
    # A full, confident disc is a vertex. A small island that never gets confident is the
    # kind of false alarm a net leaves along thick strokes; a small but sure one stays.
    p = disc((64, 64), 16, 16, 5)
    p += disc((64, 64), 48, 16, 1.5, value=0.65)  # 7 px of 0.65: faint
    p += disc((64, 64), 16, 48, 1.5, value=0.95)  # 7 px of 0.95: small but sure
    v = find_vertices(p, expected_radius=5)
    got = sorted(map(tuple, np.round(v.points).astype(int).tolist()))
    assert got == [(16, 16), (16, 48)]
    assert len(find_vertices(p)) == 3  # without a disc size to compare with, all stay


def test_vector_eta_on_a_known_rectangle():
    edge = np.zeros((64, 64), np.float32)
    edge[30:35, 10:50] = 1.0  # a 5 px high bar along y = 32, x in [10, 50)
    none = np.zeros_like(edge)
    pts = np.array([[12.0, 32.0], [47.0, 32.0], [12.0, 10.0], [47.0, 10.0], [30.0, 32.0]])
    radii = np.zeros(len(pts))
    pairs = np.array([[0, 1], [2, 3], [0, 4]])
    eta, gap = edge_response(edge, none, pts, radii, pairs, beta=1.8)
    assert eta[0] == pytest.approx(1.0)
    assert eta[1] == pytest.approx(0.0)
    assert eta[2] == pytest.approx(1.0)
    # Half of the segment 2 -> 1 lies on paper: η is the covered share of its rectangle.
    e, g = edge_response(
        edge,
        none,
        np.array([[30.0, 32.0], [70.0, 32.0]]),
        np.zeros(2),
        np.array([[0, 1]]),
        beta=1.8,
    )
    assert e[0] == pytest.approx(0.5, abs=0.03)
    assert gap[0] == 0.0 and gap[1] > 30


def test_vector_eta_counts_vertex_pixels_near_the_ends():
    edge = np.zeros((64, 64), np.float32)
    edge[31:34, 16:44] = 1.0
    vertex = disc((64, 64), 12, 32, 4) + disc((64, 64), 48, 32, 4)
    pts = np.array([[12.0, 32.0], [48.0, 32.0]])
    eta_without, _ = edge_response(edge, vertex, pts, np.zeros(2), np.array([[0, 1]]))
    eta_with, _ = edge_response(edge, vertex, pts, np.full(2, 4.0), np.array([[0, 1]]))
    assert eta_without[0] < 0.8 < eta_with[0]


def _weak_edge_drawing():
    """A triangle whose third side the edge mask barely sees, though the ink is there."""
    corners = [(20.0, 20.0), (100.0, 20.0), (60.0, 90.0)]
    img, labels = draw([[corners[0], corners[1], corners[2], corners[0]]], corners, pen=3)
    probs = masks_from_labels(labels)
    # Weaken the edge response along side 2-0 (x < 60, below the top side).
    yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]
    weak = (labels == 1) & (xx < 55) & (yy > 28)
    probs[1][weak] = 0.2
    probs[0][weak] = 0.8
    return img, probs


def test_vector_feedback_recovers_an_edge_that_naive_inference_misses():
    img, probs = _weak_edge_drawing()
    naive = vectorise_masks(img, probs, VectorParams(i_max=0))
    fed = vectorise_masks(img, probs, VectorParams(i_max=10))
    deg_naive = np.bincount(np.ravel(naive.edges), minlength=len(naive.vertices))
    deg_fed = np.bincount(np.ravel(fed.edges), minlength=len(fed.vertices))
    assert sorted(deg_naive.tolist()).count(1) == 2  # the weak side is missing: an open path
    assert set(deg_fed.tolist()) == {2}  # recovered: a closed triangle
    assert len(fed.strokes) == 1 and np.allclose(fed.strokes[0][0], fed.strokes[0][-1])
    assert fed.iterations >= 1

    # The loop's first graph is the naive one (vertex numbering may differ: unused chain
    # vertices are dropped from each result, so compare the segments).
    def segments(g, edges):
        return sorted(
            tuple(sorted(map(tuple, g.vertices[[a, b]].round(3).tolist()))) for a, b in edges
        )

    assert segments(fed, fed.history[0]) == segments(naive, naive.edges)


def test_vector_feedback_removes_an_edge_without_ink():
    corners = [(20.0, 20.0), (100.0, 20.0), (60.0, 90.0)]
    img, labels = draw([[corners[0], corners[1], corners[2]]], corners, pen=3)
    probs = masks_from_labels(labels)
    ink = binarise(img)
    v = find_vertices(probs[2])
    # The mask hallucinates the side 2-0 that was never drawn.
    hallucinated = np.zeros_like(probs[1])
    import cv2

    cv2.line(hallucinated, (60, 90), (20, 20), 0.6, 3)
    p_edge = np.maximum(probs[1], hallucinated * (probs[2] < 0.5))
    pen = estimate_pen_width(ink)
    pairs = {(int(a), int(b)) for a, b in all_pairs(len(v))}  # offer every pair
    args = (p_edge, probs[2], v.points, island_radii(v), ink, pen)
    naive = infer_edges(*args, EdgeParams(i_max=0), chain_links=pairs)
    fed = infer_edges(*args, EdgeParams(i_max=10), chain_links=pairs)
    assert len(naive.edges) == 3
    assert len(fed.edges) == 2


@pytest.mark.parametrize(
    ("edges", "strokes"),
    [
        ([(0, 1), (1, 2), (2, 3), (3, 0)], 1),  # a closed square: one circuit
        ([(0, 1), (1, 2), (1, 3)], 2),  # a T: three odd ends pair into two strokes (one spare)
        ([(0, 1), (0, 2), (0, 3), (0, 4)], 2),  # an X: four ends
        ([(0, 1), (2, 3)], 2),  # two components
    ],
)
def test_vector_euler_stroke_counts(edges, strokes):
    verts = np.random.default_rng(0).uniform(0, 100, (5, 2))
    assert len(graph_to_strokes(verts, edges)) == strokes


def test_vector_a_junction_the_vertex_mask_misses_still_traces_the_whole_loop():
    # A held-out kanji shaped like a "6": its tail runs into its loop at a shallow angle,
    # where thinning leaves no clean branch pixel. With the junction's vertex disc taken out
    # of the masks (a segmenter that missed it), the loop must still be traced all the way
    # round, not dropped with the part of the piece that its longest path leaves out.
    from training.lines.sample import make_sample

    s = make_sample("kanjivg", "test", 0, size=512, pen_width=2.0)
    junction = [v for v, k in zip(s.vertices, s.kinds, strict=True) if k == "cross"]
    assert junction, "the fixture drawing changed: it should have its T-junction"
    labels = s.labels.copy()
    x, y = junction[0]
    yy, xx = np.mgrid[: labels.shape[0], : labels.shape[1]]
    labels[((xx - x) ** 2 + (yy - y) ** 2 <= 16) & (labels == 2)] = 1  # the missed vertex
    g = vectorise_masks(s.image, masks_from_labels(labels), VectorParams(pen_width=2.0))
    truth = resample([np.asarray(st, np.float64) for st in s.strokes])
    traced = resample([g.vertices[[a, b]] for a, b in g.edges])
    dist, _ = cKDTree(traced).query(truth)
    assert float(np.mean(dist <= 1.5)) > 0.97, f"{np.mean(dist <= 1.5):.2f} of the drawing traced"


@pytest.mark.parametrize("pen", [2.0, 6.0])
def test_vector_a_ring_without_vertices_is_traced_all_the_way_round(pen):
    # An "O" drawn as one closed stroke has no vertex at all: its skeleton is a ring, whose
    # longest path is only half of it. The whole ring must come out, as one closed stroke.
    import cv2

    img = np.full((256, 256), 255, np.uint8)
    cv2.ellipse(img, (128, 128), (80, 50), 20, 0, 360, 0, int(pen), cv2.LINE_AA)
    labels = np.where(img < 128, 1, 0).astype(np.uint8)  # all ink is edge: no vertex disc
    g = vectorise_masks(img, masks_from_labels(labels), VectorParams(pen_width=pen))
    t = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    a, b, rot = 80, 50, np.radians(20)
    truth = np.stack(
        [
            128 + a * np.cos(t) * np.cos(rot) - b * np.sin(t) * np.sin(rot),
            128 + a * np.cos(t) * np.sin(rot) + b * np.sin(t) * np.cos(rot),
        ],
        axis=1,
    )
    traced = resample([g.vertices[[a_, b_]] for a_, b_ in g.edges])
    dist, _ = cKDTree(traced).query(truth)
    assert float(np.mean(dist <= 1.5)) > 0.97, f"{np.mean(dist <= 1.5):.2f} of the ring traced"
    assert len(g.strokes) == 1


def test_vector_sparse_ink_on_grainy_paper_is_not_taken_for_paper():
    # One thin line on textured paper: Otsu alone splits the paper's own histogram and calls
    # a third of the page ink; the threshold must stay clear of the grain.
    rng = np.random.default_rng(3)
    import cv2

    grain = cv2.GaussianBlur(rng.normal(0, 1, (256, 256)), (0, 0), 0.8)
    paper = 225 + 15 * grain / grain.std()  # grain of 15 grey levels
    img = np.clip(paper, 0, 255).astype(np.uint8)
    cv2.line(img, (40, 60), (210, 190), 95, 2, cv2.LINE_AA)
    truth = np.zeros_like(img)
    cv2.line(truth, (40, 60), (210, 190), 1, 2, cv2.LINE_AA)
    ink = binarise(img)
    assert ink.mean() < 3 * truth.astype(bool).mean()
    assert (ink & truth.astype(bool)).sum() >= 0.8 * truth.astype(bool).sum()
    # Clean paper keeps Otsu's threshold as it was, and so does a page mostly inked, whose
    # median is ink: its ink fraction must still show (check_drawing warns or refuses).
    clean = np.full((64, 64), 255, np.uint8)
    cv2.line(clean, (5, 5), (60, 50), 0, 3, cv2.LINE_AA)
    inked = np.full((64, 64), 40, np.uint8)
    inked[:, :28] = 235
    for page in (clean, inked):
        t, _ = cv2.threshold(page, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        assert np.array_equal(binarise(page), page <= min(t, 250))


def test_vector_a_small_ring_of_close_vertices_keeps_its_sides():
    # A dot drawn as a small square (Hershey's ":"): its corner discs leave under a pen width
    # of ink between them, too short to trace, so the sides rest on the nearly-touching rule.
    corners = [(60.0, 60.0), (72.0, 60.0), (72.0, 72.0), (60.0, 72.0)]
    img, labels = draw([[*corners, corners[0]]], corners, pen=4)
    g = vectorise_masks(img, masks_from_labels(labels), VectorParams(pen_width=4.0))
    assert len(g.vertices) == 4
    assert sorted(np.bincount(np.ravel(g.edges), minlength=4).tolist()) == [2, 2, 2, 2]


def test_vector_feedback_keeps_edges_that_lie_on_thin_ink():
    # At a thin pen a chord a fraction of a pixel off its line drew pixels just beside the
    # ink, and the loop took that for a false positive and dropped true edges. Three held-out
    # drawings where it did: with ground-truth masks, no edge on the ink may go.
    import cv2

    from training.lines.sample import make_sample

    dropped = []
    for source, index in (("hershey", 2), ("hershey", 11), ("doodle", 9)):
        s = make_sample(source, "val", index, size=256, pen_width=1.0)
        g = vectorise_masks(s.image, masks_from_labels(s.labels), VectorParams())
        near_ink = cv2.dilate((s.labels > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        for a, b in set(map(tuple, g.history[0])) - set(map(tuple, g.edges)):
            t = np.linspace(0.2, 0.8, 13)[:, None]
            pts = np.round(g.vertices[a] * (1 - t) + g.vertices[b] * t).astype(int)
            if near_ink[pts[:, 1], pts[:, 0]].mean() > 0.9:
                dropped.append((source, index, a, b))
    assert not dropped, dropped


def test_vector_a_spur_shorter_than_the_pen_at_a_junction_is_dropped():
    from daemon.vector.edges import drop_spurs

    # A T: arms of 30 px, and at the junction (0) a 5-px stub (4) and, elsewhere, a 20-px end.
    pts = np.array([[50, 50], [20, 50], [80, 50], [50, 80], [50, 45], [80, 70]], float)
    edges = [(0, 1), (0, 2), (0, 3), (0, 4), (2, 5)]
    kept = drop_spurs(pts, edges, min_length=8.0)
    assert (0, 4) not in kept and len(kept) == 4  # the stub under a pen width goes
    assert (2, 5) in kept  # an end hanging off a corner (degree 2 there) is a stroke's end
    assert drop_spurs(pts, edges, min_length=4.0) == edges  # a pen of 4: the stub is a stroke
    # A lone segment and a path keep their ends.
    assert drop_spurs(pts, [(1, 0), (0, 2)], 100.0) == [(1, 0), (0, 2)]


def _shallow_fork(pen: int, angle: float, marked: bool):
    """A stroke leaving a vertical line at (80, 50) at ``angle`` degrees: their inks run as
    one line for 20-30 px past the junction, so the trace forks only where they part. With
    ``marked`` the masks have the junction's vertex disc (as the segmenter may), else not."""
    from vector_helpers import draw

    from daemon.vector.graph import masks_from_labels, vectorise_masks
    from daemon.vector.metrics import degrees

    t = np.tan(np.radians(angle))
    ends = [(80, 10), (80, 150), (80 + 100 * t, 150)]
    img, lab = draw(
        [[ends[0], ends[1]], [(80, 50), ends[2]]], ends + ([(80, 50)] if marked else []), 160, pen
    )
    g = vectorise_masks(img, masks_from_labels(lab))
    return g.vertices[degrees(len(g.vertices), g.edges) >= 3]


@pytest.mark.parametrize("pen, angle", [(2, 10), (3, 14), (4, 12), (6, 12)])
def test_vector_a_junction_marked_where_inks_run_together_gets_its_fork(pen, angle):
    """join_hidden_junctions: the fork 20-32 px down the merged ink moves to the island."""
    junctions = _shallow_fork(pen, angle, marked=True)
    assert len(junctions) == 1 and np.hypot(*(junctions[0] - (80, 50))) < 1.0


@pytest.mark.parametrize("pen, angle", [(3, 14), (4, 12), (6, 12)])
def test_vector_an_unmarked_shallow_fork_moves_back_to_where_its_branches_meet(pen, angle):
    """move_forks_back: with no island there, the fork comes back from 20-32 px to within a
    pen width and 2 px of the true junction."""
    junctions = _shallow_fork(pen, angle, marked=False)
    assert len(junctions) == 1 and np.hypot(*(junctions[0] - (80, 50))) < pen + 2


def test_vector_fork_rules_leave_corners_and_wide_forks_alone():
    from daemon.vector.edges import join_hidden_junctions, move_forks_back

    # Island 0 is a corner (90 degrees) with a fork 3 along its chain: a corner stays one.
    pts = np.array([[0, 0], [-20, 0], [0, 10], [0, 20], [-5, 40], [5, 40]], float)
    edges = [(0, 1), (0, 2), (2, 3), (3, 4), (3, 5)]
    assert join_hidden_junctions(pts, edges, n_islands=2, max_gap=40.0) == edges
    # The same, island 0 on a straight line: it takes the fork's branches.
    pts[1] = (0, -20)
    joined = join_hidden_junctions(pts, edges, n_islands=2, max_gap=40.0)
    assert sorted(joined) == [(0, 1), (0, 4), (0, 5)]
    assert join_hidden_junctions(pts, edges, n_islands=2, max_gap=15.0) == edges  # too far
    # A fork whose branches part at 90 degrees (a plain T) stays where it is.
    t_pts = np.array([[0, -30], [0, -15], [0, 0], [-20, 20], [20, 20]], float)
    t_edges = [(0, 1), (1, 2), (2, 3), (2, 4)]
    moved, kept = move_forks_back(t_pts, t_edges, n_islands=1, pen=3.0, max_shift=22.0)
    assert kept == t_edges and np.array_equal(moved, t_pts)


def _grainy_page(seed: int = 5, size: int = 160) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    grain = cv2.GaussianBlur(rng.normal(0, 1, (size, size)), (0, 0), 1.0)
    return np.clip(220 + 6 * grain / grain.std(), 0, 255).astype(np.uint8)


def test_vector_mask_evidence_off_the_ink_is_ignored():
    # A net that calls grainy paper "edge" (as one trained on levelled lamp-lit pages did on a
    # third of a page) must not turn the paper into strokes: one line is one stroke.
    import cv2

    img = _grainy_page()
    cv2.line(img, (20, 30), (140, 120), 60, 3, cv2.LINE_AA)
    _, labels = draw([[(20, 30), (140, 120)]], [(20, 30), (140, 120)], size=160)
    masks = masks_from_labels(labels)
    flood = labels == 0  # the whole paper called edge
    masks[1][flood], masks[0][flood] = 0.6, 0.4
    g = vectorise_masks(img, masks, VectorParams(pen_width=3))
    assert len(g.strokes) == 1  # ungated, the page is one blob and yields no stroke at all
    ends = g.vertices[degrees(len(g.vertices), g.edges) == 1]
    assert len(ends) == 2
    assert cKDTree(ends).query([(20, 30), (140, 120)])[0].max() < 3
    gated = gate_masks(masks, img, binarise(img))
    far = flood & ~(cv2.dilate(labels, np.ones((5, 5), np.uint8)) > 0)
    assert np.mean(gated[1][far] > 0) < 0.002  # the grain's darkest specks may stay


def test_vector_the_ink_gate_keeps_a_faint_stroke_the_binarisation_breaks():
    # A faint pencil line, its middle lighter than the binarised ink but still 4 grain
    # deviations below the paper: the gate keeps the net's evidence all along it.
    import cv2

    img = _grainy_page()
    cv2.line(img, (20, 80), (140, 80), 150, 2, cv2.LINE_AA)
    cv2.line(img, (60, 80), (100, 80), 195, 2, cv2.LINE_AA)  # the lighter stretch
    ink = binarise(img)
    assert not ink[79:82, 70:90].any()  # the binarisation breaks the line
    probs = np.zeros((3, *img.shape), np.float32)
    probs[0] = 1.0
    probs[:, 79:82, 20:141] = np.array([0.1, 0.9, 0.0])[:, None, None]
    gated = gate_masks(probs, img, ink)
    assert (gated[1][80, 22:139] == np.float32(0.9)).all()


class _Net:
    """A stand-in segmenter with a calibrated vertex threshold, as a shipped card records."""

    name = "seg"

    def __init__(self, masks: np.ndarray, vertex_threshold: float | None) -> None:
        self.masks, self.vertex_threshold = masks, vertex_threshold

    def predict(self, gray: np.ndarray) -> np.ndarray:
        return self.masks


def test_vector_the_segmenter_s_vertex_threshold_is_used_unless_one_is_given():
    img, labels = draw([[(20, 64), (108, 64)]], [(20, 64), (108, 64), (64, 64)], size=128)
    masks = masks_from_labels(labels)
    masks[2][labels == 2] = 0.0
    masks[1][labels == 2] = 0.4
    masks[2][labels == 2] = 0.6  # every vertex island at 0.6: kept at 0.5, gone at 0.7
    fixed = VectorParams(pen_width=3, i_max=0)
    many = vectorise(img, fixed, _Net(masks, None))
    few = vectorise(img, fixed, _Net(masks, 0.7))
    assert len(many.vertices) > len(few.vertices)
    again = vectorise(
        img, VectorParams(pen_width=3, i_max=0, vertex_threshold=0.5), _Net(masks, 0.7)
    )
    assert len(again.vertices) == len(many.vertices)


@pytest.mark.parametrize("dtype", [bool, np.int32, np.uint8, np.float32])
def test_vector_where_is_nonzero(dtype):
    from daemon.vector.vertices import where

    rng = np.random.default_rng(4)
    for shape in ((1, 1), (7, 13), (64, 48)):
        a = (rng.random(shape) < 0.3) * rng.integers(1, 5, shape)
        a = a.astype(dtype)
        got, want = where(a), np.nonzero(a)
        assert all(np.array_equal(g, w) for g, w in zip(got, want, strict=True))


def test_vector_pinholes_are_filled_and_counters_stay_open():
    from daemon.vector.vertices import fill_pinholes

    mask = np.zeros((40, 40), bool)
    mask[5:35, 5:35] = True
    mask[10, 10] = mask[20, 20:22] = False  # pinholes of 1 and 2 px
    mask[25:31, 25:31] = False  # a counter of 36 px
    mask[0:3, 0:3] = False  # background that reaches the border is no hole
    filled = fill_pinholes(mask, max_area=16)
    assert filled[10, 10] and filled[20, 20:22].all()
    assert not filled[25:31, 25:31].any() and not filled[0:3, 0:3].any()
    assert np.array_equal(fill_pinholes(mask, max_area=0.5), mask)


def test_vector_a_speckled_thick_stroke_is_one_stroke():
    # Faint ink at a thick pen binarises as a band full of pinholes (paper grain shows through),
    # and the segmenter's edge mask has holes there too. Thinned as it is, the band's
    # centreline runs round each hole: false junctions and spurs all along one stroke.
    import cv2

    rng = np.random.default_rng(5)
    img = np.full((160, 320), 255, np.uint8)
    cv2.line(img, (30, 80), (290, 80), 150, 9, cv2.LINE_AA)
    labels = np.where(img < 200, 1, 0).astype(np.uint8)
    band = np.flatnonzero(labels[76:85, 40:280].ravel())
    holes = rng.choice(band, 40, replace=False)
    ys, xs = np.divmod(holes, 240)
    labels[76 + ys, 40 + xs] = 0
    img[76 + ys, 40 + xs] = 235
    # The ends get vertex discs, as the labels would give them.
    for x in (30, 290):
        labels[disc(labels.shape, x, 80, 6.5) > 0] = 2
    g = vectorise_masks(img, masks_from_labels(labels), VectorParams(pen_width=9.0))
    deg = degrees(len(g.vertices), g.edges)
    assert len(g.strokes) == 1 and int((deg >= 3).sum()) == 0 and int((deg == 1).sum()) == 2


def test_vector_the_pen_of_speckled_ink_is_read_from_the_masks():
    # Faint ink at a thick pen binarises as speckle: twice its area over its outline reads a
    # pen of a few px. Where the masks read a clearly wider one, the graph stage takes theirs.
    import cv2

    rng = np.random.default_rng(8)
    img = np.full((160, 320), 255, np.uint8)
    cv2.line(img, (30, 80), (290, 80), 150, 9, cv2.LINE_AA)
    labels = np.where(img < 200, 1, 0).astype(np.uint8)
    band = np.flatnonzero(labels.ravel())
    img.ravel()[rng.choice(band, len(band) // 3, replace=False)] = 240
    assert estimate_pen_width(binarise(img)) < 5
    g = vectorise_masks(img, masks_from_labels(labels), VectorParams())
    assert 8 <= g.pen_width <= 11
    assert len(g.strokes) == 1
    # Clean ink keeps its own reading, and a named pen is used as given.
    clean = np.where(labels > 0, 60, 255).astype(np.uint8)
    g = vectorise_masks(clean, masks_from_labels(labels), VectorParams())
    assert g.pen_width == pytest.approx(estimate_pen_width(binarise(clean)))
    assert vectorise_masks(img, masks_from_labels(labels), VectorParams(pen_width=5)).pen_width == 5


def test_vector_fill_pinholes_takes_a_0_1_mask_too():
    from daemon.vector.vertices import fill_pinholes

    mask = np.zeros((12, 12), np.uint8)
    mask[2:10, 2:10] = 1
    mask[5, 5] = 0
    filled = fill_pinholes(mask, 4)
    assert filled.dtype == bool and filled[2:10, 2:10].all() and not filled[0].any()


def _graph_of(polylines, vertices, size, pen):
    from daemon.vector.graph import masks_from_labels, vectorise_masks

    img, lab = draw(polylines, vertices, size, pen)
    g = vectorise_masks(img, masks_from_labels(lab))
    return g, degrees(len(g.vertices), g.edges)


@pytest.mark.parametrize("pen", [2, 3])
def test_vector_a_short_piece_between_two_corners_stays_an_edge(pen):
    """Two corners 12 px apart: the ink between their islands runs close to both all along,
    and must not be cut there as a trace brushing past a third island would be."""
    corners = [(60, 40), (67, 50)]
    line = [(20, 40), *corners, (110, 50)]
    g, deg = _graph_of([line], [line[0], *corners, line[-1]], 128, pen)
    assert np.count_nonzero(deg == 1) == 2 and np.count_nonzero(deg >= 3) == 0
    assert len(graph_to_strokes(g.vertices, g.edges)) == 1


def test_vector_a_thin_diagonal_band_is_traced_end_to_end():
    """Zhang-Suen thinning eats a 2.8 px band at 45 degrees from its blunt end, here half of
    it: the trace then ended mid-line and left the far end's island without an edge."""
    import cv2

    from daemon.vector.graph import masks_from_labels, vectorise_masks
    from daemon.vector.vertices import centreline

    img = np.full((128, 128), 255, np.uint8)
    for r in range(30, 100):
        img[r, r - 1 : r + 3] = 0  # 4 px across each row
    labels = (img < 128).astype(np.uint8)
    for x, y in ((30, 30), (100, 99)):
        cv2.circle(labels, (x, y), 3, 2, -1)
    g = vectorise_masks(img, masks_from_labels(labels))
    deg = degrees(len(g.vertices), g.edges)
    assert np.count_nonzero(deg == 0) == 0 and len(g.strokes) == 1
    ends = g.vertices[deg == 1]
    assert len(ends) == 2 and cKDTree(ends).query([(30, 30), (100, 99)])[0].max() < 1.5
    rows = np.flatnonzero(centreline(img < 128, 2.8).any(axis=1))
    assert rows.min() <= 32 and rows.max() >= 97  # the skeleton spans the band


@pytest.mark.parametrize("pen", [2, 3, 4])
def test_vector_a_diagonal_line_ends_at_its_islands(pen):
    line = [(30, 30), (100, 100)]
    g, deg = _graph_of([line], line, 128, pen)
    ends = g.vertices[deg == 1]
    assert len(ends) == 2 and cKDTree(ends).query(line)[0].max() < 1.5


@pytest.mark.parametrize("pen, angle", [(2, 10), (4, 10), (8, 12)])
def test_vector_a_narrow_v_whose_sides_run_as_one_ink_is_a_corner(pen, angle):
    """Two lines meeting at a sharp corner run as one ink for a while before they part: the
    trace forks there, and the fork with its stub of merged ink down to the corner would be
    a junction and an end the drawing does not have (move_forks_back)."""
    t = np.tan(np.radians(angle / 2))
    apex, a, b = (80, 150), (80 - 130 * t, 20), (80 + 130 * t, 20)
    g, deg = _graph_of([[a, apex, b]], [a, apex, b], 160, pen)
    assert np.count_nonzero(deg >= 3) == 0 and np.count_nonzero(deg == 1) == 2
    corner = g.vertices[np.argmax(g.vertices[:, 1])]
    assert np.hypot(*(corner - apex)) < 2.0 and deg[np.argmax(g.vertices[:, 1])] == 2


def test_vector_a_trace_that_stops_short_of_an_island_over_unbroken_ink_joins_it(monkeypatch):
    """Thinning can stop a line's centreline several px short of the island its ink runs
    into (on a diagonal 2-3 px line at a kanji stroke's start, 7 px): the trace's end joins
    that island over the ink, not as a stroke end of its own."""
    import daemon.vector.vertices as vertices

    thinned = vertices.centreline

    def stops_short(mask: np.ndarray, pen_width: float) -> np.ndarray:
        sk = thinned(mask, pen_width)
        yy, xx = np.mgrid[: mask.shape[0], : mask.shape[1]]
        sk[np.hypot(xx - 30, yy - 30) < 12] = False  # 9 px short of the island's edge
        return sk

    monkeypatch.setattr(vertices, "centreline", stops_short)
    line = [(30, 30), (100, 100)]
    g, deg = _graph_of([line], line, 128, 2)
    ends = g.vertices[deg == 1]
    assert len(ends) == 2 and cKDTree(ends).query(line)[0].max() < 1.5


def test_vector_a_stroke_running_on_past_a_corner_island_is_a_junction_and_an_end():
    """A corner island where a stroke runs 20 px on past another (the trace took the stub
    for a bulge of the corner): the corner becomes a junction on the crossed stroke and a
    stroke end at the overshoot's tip; a clean corner stays one (split_corner_stubs)."""
    from daemon.vector.edges import split_corner_stubs

    pen = 3.0
    img, _ = draw([[(50, 60), (50, 100)], [(10, 60), (70, 60)]], [], 128, int(pen))
    pts = np.array([[52, 61], [10, 60], [50, 80], [50, 100]], float)
    out, edges = split_corner_stubs(pts, [(0, 1), (0, 2), (2, 3)], 1, img < 128, pen)
    assert sorted(edges) == [(0, 1), (0, 2), (0, 4), (2, 3)]
    assert np.hypot(*(out[0] - (50, 60))) < pen  # the junction
    assert np.hypot(*(out[4] - (70, 60))) < 2.0  # the stub's tip, within its cap
    # An L corner (the strokes stop where they meet) keeps its corner.
    img, _ = draw([[(10, 60), (50, 60), (50, 100)]], [], 128, int(pen))
    pts = np.array([[50, 60], [10, 60], [50, 100]], float)
    kept_pts, kept = split_corner_stubs(pts, [(0, 1), (0, 2)], 1, img < 128, pen)
    assert kept == [(0, 1), (0, 2)] and np.array_equal(kept_pts, pts)


@pytest.mark.parametrize("gap, pieces", [(3, 1), (9, 2)])
def test_vector_stroke_ends_whose_inks_nearly_touch_are_joined(gap, pieces):
    """A line broken by a gap under a pen width and 2 px (faint pencil fading for a pixel or
    two, or two strokes drawn to meet) is one stroke, as the labels count it; a wider gap
    leaves two (join_close_ends)."""
    pen = 3
    left, right = [(10, 60), (60, 60)], [(60 + gap + pen, 60), (118, 60)]
    g, deg = _graph_of([left, right], [left[0], right[1]], 128, pen)
    assert len(g.strokes) == pieces and np.count_nonzero(deg == 1) == 2 * pieces
