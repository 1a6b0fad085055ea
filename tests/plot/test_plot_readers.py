"""Reading drawings: graph JSON, stroke JSON, SVG with curves, G-code; bad inputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from daemon.plot.document import CSS_PX_MM, Document, DocumentError
from daemon.plot.readers import document_to_json, read_bytes, read_gcode, read_path

SAMPLES = Path(__file__).resolve().parents[2] / "samples" / "plot"


def test_graph_json_becomes_minimal_strokes_in_mm() -> None:
    doc = read_path(SAMPLES / "house.graph.json")
    assert not doc.physical
    assert doc.width == pytest.approx(512 * CSS_PX_MM)
    assert doc.stroke_count > 0
    g = json.loads((SAMPLES / "house.graph.json").read_text())
    n_edges = len(g["edges"])
    assert sum(len(s) - 1 for s in doc.strokes()) == n_edges


def test_graph_json_with_strokes_as_indices_or_points() -> None:
    base = {"width": 100, "height": 50, "vertices": [[0, 0], [10, 0], [10, 10]], "edges": []}
    a = read_bytes(json.dumps({**base, "strokes": [[0, 1, 2]]}).encode())
    b = read_bytes(json.dumps({**base, "strokes": [[[0, 0], [10, 0], [10, 10]]]}).encode())
    np.testing.assert_allclose(next(a.strokes()), next(b.strokes()))
    np.testing.assert_allclose(next(a.strokes())[1], [10 * CSS_PX_MM, 0])


def test_stroke_document_json_round_trips() -> None:
    doc = Document.from_strokes([np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 1.0]])], 20, 10)
    back = read_bytes(json.dumps(document_to_json(doc)).encode())
    assert back.width == 20 and back.physical
    np.testing.assert_allclose(next(back.strokes()), next(doc.strokes()))


def test_svg_curves_are_flattened_within_tolerance() -> None:
    svg = b"""<svg xmlns="http://www.w3.org/2000/svg" width="40mm" height="40mm"
      viewBox="0 0 40 40"><circle cx="20" cy="20" r="10"/></svg>"""
    for tol in (0.5, 0.05):
        doc = read_bytes(svg, tolerance=tol)
        pts = next(doc.strokes())
        r = np.hypot(pts[:, 0] - 20, pts[:, 1] - 20)
        np.testing.assert_allclose(r, 10, atol=1e-3)  # vertices lie on the circle
        # Chord midpoints deviate from the circle by at most the tolerance.
        mid = (pts[1:] + pts[:-1]) / 2
        assert 10 - np.hypot(mid[:, 0] - 20, mid[:, 1] - 20).min() <= tol + 1e-9
    coarse, fine = read_bytes(svg, tolerance=0.5), read_bytes(svg, tolerance=0.05)
    assert len(next(fine.strokes())) > len(next(coarse.strokes()))


def test_svg_sample_has_layers_and_mm_page() -> None:
    doc = read_path(SAMPLES / "curves.svg")
    assert (doc.width, doc.height) == pytest.approx((60, 40))
    assert [ly.name for ly in doc.layers] == ["outline", "detail"]
    x0, y0, x1, y1 = doc.bounds()
    assert x0 >= 3.9 and x1 <= 56.1 and y0 >= 3.9 and y1 <= 36.1


def test_gcode_reader_reads_draw_moves_and_flips_y() -> None:
    text = "G21 G90\nG0 X0 Y10\nG1 X10 Y10 F500\nG1 X10 Y0\nG0 Z5\nG0 X20 Y0\nG1 X20 Y10\n"
    doc = read_gcode(text)
    strokes = list(doc.strokes())
    assert len(strokes) == 2
    np.testing.assert_allclose(strokes[0], [[0, 0], [10, 0], [10, 10]])  # y flipped: page y-down
    inch = read_gcode("G20\nG0 X0 Y0\nG1 X1 Y0 F10\n")
    assert next(inch.strokes())[1][0] == pytest.approx(25.4)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"\x89PNG\r\n\x1a\n\x00\x00", "not a drawing DHI can read"),
        (b"hello world, this is a letter", "not a drawing DHI can read"),
        (b"{not json", "does not parse"),
        (b'{"foo": 1}', "vertices"),
        (b'{"width": 10, "height": 10, "vertices": [[0, NaN]], "edges": [[0, 0]]}', "NaN"),
        (b'{"width": -1, "height": 10, "vertices": [], "edges": []}', "positive"),
        (b'{"width": 10, "height": 10, "vertices": [[0, 0]], "edges": [[0, 5]]}', "outside"),
        (b"<svg xmlns='http://www.w3.org/2000/svg'><path d='M0 0 L", "SVG"),
    ],
)
def test_bad_inputs_get_clear_errors(data: bytes, message: str) -> None:
    try:
        doc = read_bytes(data, name="in.x")
    except DocumentError as exc:
        assert message in str(exc)
        return
    # A truncated SVG may parse to nothing: then the drawing is empty, which check() reports.
    with pytest.raises(DocumentError, match="empty"):
        doc.check()


def test_empty_drawing_and_missing_file() -> None:
    doc = read_bytes(b'{"width": 10, "height": 10, "vertices": [], "edges": []}')
    with pytest.raises(DocumentError, match="empty"):
        doc.check()
    with pytest.raises(DocumentError, match="no such file"):
        read_path("/nonexistent/drawing.svg")
