"""Pages drawn with a pen thicker than the net was trained on are read scaled down to an
8-px pen (daemon/vector/graph.py `PEN_MAX`), and the graph comes back in the page's pixels."""

from __future__ import annotations

import pytest

from daemon import weights
from daemon.ops import Job
from daemon.vector.graph import PEN_MAX, VectorParams, vectorise
from daemon.vector.metrics import dhi_drawing, evaluate, gt_drawing, pooled
from daemon.vector.ops import vectorise_op
from training.lines.sample import make_sample

has_net = pytest.mark.skipif(not (weights.WEIGHTS_DIR / "seg.pt").exists(), reason="no seg weights")


def test_a_thin_pen_is_read_at_full_size():
    s = make_sample("hershey", "val", 0, size=512, pen_width=8.0)
    g = vectorise(s.image, segmenter="classical")
    assert g.scale == 1.0 and g.pen_width < PEN_MAX


def test_a_thick_pen_graph_comes_back_in_page_pixels():
    s = make_sample("kanjivg", "val", 1, size=768, pen_width=20.0)
    g = vectorise(s.image, segmenter="classical")
    assert 0.3 < g.scale < 0.5  # an 8-px pen out of about 20
    assert (g.width, g.height) == (768, 768) and g.masks.shape == (3, 768, 768)
    assert g.ink.shape == (768, 768) and 16 < g.pen_width < 24
    # Every vertex and stroke point lies on the page's own ink (pixel centres kept).
    on_ink = lambda p: s.labels[int(round(p[1])), int(round(p[0]))] > 0  # noqa: E731
    assert all(on_ink(v) for v in g.vertices)
    assert all(on_ink(p) for st in g.strokes for p in st)
    job = Job("t", "vectorise", {"segmenter": "classical"}, {"image": s.image[:, :, None]})
    job_result = vectorise_op(job)
    assert job_result.result["info"]["scale"] == pytest.approx(g.scale, abs=1e-3)


@has_net
def test_thick_pens_read_scaled_beat_read_as_they_are():
    # A 24-px pen at 1024²: far past the 1-10 px the net was trained on.
    samples = [
        make_sample(src, "val", i, size=1024, pen_width=24.0)
        for src in ("kanjivg", "doodle")
        for i in range(2)
    ]
    scaled, raw = [], []
    for s in samples:
        gt = gt_drawing(s)
        scaled.append(evaluate(dhi_drawing(vectorise(s.image)), gt))
        raw.append(evaluate(dhi_drawing(vectorise(s.image, VectorParams(rescale=False))), gt))
    assert pooled(scaled)["vertex_f1"] > pooled(raw)["vertex_f1"] + 0.3
