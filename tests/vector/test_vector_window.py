"""The reading window (daemon/vector/graph.py `reading_window`): the vectoriser segments and
reads only the part of the page with ink, on the net's grid, and gives the graph it gives
when it reads the whole page, in the page's own pixels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from daemon.vector import graph
from daemon.vector.graph import VectorParams, vectorise, working_page
from daemon.vector.segment import load_default


def page_with_sketch(h: int = 480, w: int = 720, seed: int = 0) -> np.ndarray:
    """Grainy paper with a small sketch (a triangle and a crossing stroke) near one corner."""
    rng = np.random.default_rng(seed)
    page = np.clip(rng.normal(238, 3, (h, w)), 0, 255).astype(np.uint8)
    tri = np.int32([[520, 300], [640, 300], [580, 410]]) * 16
    cv2.polylines(page, [tri], True, 40, 3, cv2.LINE_AA, 4)
    cv2.line(page, (500 * 16, 350 * 16), (660 * 16, 360 * 16), 40, 3, cv2.LINE_AA, 4)
    return page


@pytest.fixture(scope="module")
def net():
    seg = load_default()
    if seg is None:
        pytest.skip("no seg weights")
    return seg


def test_window_lies_on_the_grid_round_the_ink():
    page = page_with_sketch()
    pg = working_page(page, align=16)
    y0, y1, x0, x1 = pg.window
    assert y0 % 16 == 0 and x0 % 16 == 0
    # Sides in whole steps (the backends set up kernels once per size), or up to the page's edge.
    step = graph.READ_SIDE_STEP
    assert (y1 - y0) % step == 0 or y1 == 480
    assert (x1 - x0) % step == 0 or x1 == 720
    ink_rows, ink_cols = np.flatnonzero(pg.work_ink.any(1)), np.flatnonzero(pg.work_ink.any(0))
    assert y0 <= ink_rows[0] - graph.READ_MARGIN and x0 <= ink_cols[0] - graph.READ_MARGIN
    assert y1 >= ink_rows[-1] + graph.READ_MARGIN and x1 >= ink_cols[-1] + graph.READ_MARGIN
    assert (y1 - y0) * (x1 - x0) < 0.3 * page.size  # a corner sketch: under a third of the page
    # The same sketch a few pixels away reads through a window of the same size.
    moved = working_page(np.roll(page, (-7, -23), axis=(0, 1)), align=16).window
    assert (moved[1] - moved[0], moved[3] - moved[2]) == (y1 - y0, x1 - x0)
    # No grid known: the whole page. The classical masks have no grid: a tight window.
    assert working_page(page, align=None).window == (0, 480, 0, 720)
    assert working_page(page, align=1).window[2] == ink_cols[0] - graph.READ_MARGIN - 1


def test_grain_specks_do_not_stretch_the_window_but_faint_strokes_do():
    page = page_with_sketch()
    specked = page.copy()
    specked[[5, 470, 10, 400], [5, 10, 700, 30]] = 200  # lone dark grains far from the sketch
    assert working_page(specked, align=16).window == working_page(page, align=16).window
    faint = page.copy()
    cv2.line(faint, (40, 60), (200, 60), 215, 2)  # a light pencil line, too faint to binarise
    pg = working_page(faint, align=16)
    assert not pg.work_ink[55:66, 60:180].any()
    assert pg.window[0] <= 60 - graph.READ_MARGIN and pg.window[2] <= 40


def test_windowed_graph_is_the_whole_page_graph_in_page_pixels(net):
    page = page_with_sketch()
    prm = VectorParams()
    windowed = vectorise(page, prm, net)
    whole = vectorise(page, VectorParams(window=False), net)
    assert len(windowed.edges) >= 4 and windowed.edges == whole.edges
    np.testing.assert_allclose(windowed.vertices, whole.vertices, atol=0.05)
    assert windowed.vertices[:, 0].min() > 480 and windowed.vertices[:, 1].min() > 280
    # Outputs cover the page: the masks buffer and the ink are page-sized, paper outside.
    assert windowed.masks.shape == (3, 480, 720) and windowed.ink.shape == (480, 720)
    assert (windowed.width, windowed.height) == (720, 480)
    y0, y1, x0, x1 = working_page(page, align=net.stride).window
    assert np.all(windowed.masks[0, :y0] == 1) and np.all(windowed.masks[1:, :, :x0] == 0)
    # On the ink the net's numbers agree to bf16 noise. On bare paper by the window's rim
    # they can differ more (the net's own edge effect, as at the page's rim), not its labels.
    np.testing.assert_allclose(
        windowed.masks[:, windowed.ink], whole.masks[:, whole.ink], atol=0.03
    )
    same = windowed.masks.argmax(0) == whole.masks.argmax(0)
    assert same.mean() > 0.999
