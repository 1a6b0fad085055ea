"""Uneven paper lighting (daemon/paper.py): a sketch photographed under a lamp is levelled
before the vectoriser reads it, even paper is left exactly as it is, and an ink fill wider
than the levelling window is not mistaken for shade."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from daemon import paper
from daemon.ops import Job
from daemon.vector import ops
from daemon.vector.graph import VectoriseError, VectorParams, binarise, vectorise
from daemon.vector.metrics import dhi_drawing, evaluate, gt_drawing
from training.lines.augment import uneven_light
from training.lines.sample import make_sample


def lamp(img: np.ndarray, strength: float, seed: int = 0) -> np.ndarray:
    return uneven_light(img, strength, np.random.default_rng(seed), "lamp")


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


@pytest.fixture(scope="module")
def drawings() -> list:
    return [
        make_sample(src, "val", i, size=256, pen_width=3.0)
        for src in ("hershey", "doodle")
        for i in range(3)
    ]


def test_even_paper_is_left_exactly_as_it_is(drawings):
    for s in drawings:
        out, spread = paper.level_paper(s.image)
        assert out is s.image and spread == 0.0
    white = np.full((64, 64), 255, np.uint8)
    assert paper.level_paper(white)[0] is white
    dark = np.full((64, 64), 20, np.uint8)  # no lit paper: its own checks speak for it
    assert paper.level_paper(dark)[0] is dark
    # Light lines on a dark page: the dilation finds the lines, not paper.
    negative = lamp(255 - drawings[0].image, 0.3)
    assert paper.level_paper(negative)[0] is negative


def test_a_lamp_lit_page_reads_like_the_even_one(drawings):
    raw, levelled = [], []
    for k, s in enumerate(drawings):
        clean = binarise(s.image)
        lit = lamp(s.image, 0.5, seed=k)
        raw.append(iou(binarise(lit), clean))
        out, spread = paper.level_paper(lit)
        assert spread > 30
        levelled.append(iou(binarise(out), clean))
    assert np.mean(raw) < 0.7, raw  # one global threshold takes the shade for ink
    assert min(levelled) > 0.95, levelled


def test_an_ink_fill_wider_than_the_window_is_not_shade(monkeypatch: pytest.MonkeyPatch):
    img = make_sample("doodle", "val", 0, size=512, pen_width=4.0).image.copy()
    cv2.ellipse(img, (256, 256), (130, 90), 30.0, 0, 360, 40, -1)
    clean = binarise(img)
    lit = lamp(img, 0.4, seed=3)
    assert iou(binarise(paper.level_paper(lit)[0]), clean) > 0.95
    # Without the surface's stand-in, the fill's middle would pass for dim paper and vanish.
    monkeypatch.setattr(paper, "HOLE_RATIO", 0.0)
    assert iou(binarise(paper.level_paper(lit)[0]), clean) < 0.8


def test_vectorise_levels_a_lit_sketch_and_says_so():
    s = make_sample("kanjivg", "val", 4, size=256, pen_width=3.0)
    lit = lamp(s.image, 0.45, seed=1)
    gt = gt_drawing(s)
    clean = evaluate(dhi_drawing(vectorise(s.image, segmenter="classical")), gt)
    g = vectorise(lit, segmenter="classical")
    assert any("lighting was uneven" in w for w in g.warnings)
    got = evaluate(dhi_drawing(g), gt)
    assert got["vertex_f1"] >= clean["vertex_f1"] - 0.1
    raw = vectorise(lit, VectorParams(level=False), segmenter="classical")
    assert not any("lighting" in w for w in raw.warnings)
    assert evaluate(dhi_drawing(raw), gt)["vertex_f1"] < got["vertex_f1"] - 0.3


def test_dim_paper_is_brought_up_so_the_net_does_not_read_it_as_ink(
    monkeypatch: pytest.MonkeyPatch,
):
    """A page photographed in dim light, or dimmed all over by a lamp off the page, has
    paper far darker than any the segmenter learnt; it took such a page for ink edge to edge."""
    from daemon.vector.segment import load_default

    net = load_default()
    if net is None:
        pytest.skip("no seg weights")
    s = make_sample("hershey", "val", 2, size=256, pen_width=3.0)
    dim = (s.image * 0.65).astype(np.uint8)  # paper at about 150 grey levels
    up, spread = paper.level_paper(dim)
    assert spread == 0.0 and np.median(up) >= 209 and np.median(dim) < 170
    assert iou(binarise(up), binarise(s.image)) > 0.9
    # Lamp-lit and levelled, the brightest paper used to keep its (dim) level.
    lit = lamp(s.image * np.float32(0.7), 0.3, seed=2)
    assert np.median(paper.level_paper(lit)[0]) >= 209

    def paper_called_ink(page: np.ndarray) -> float:
        g = vectorise(page, VectorParams(), net)
        near = cv2.dilate(g.ink.view(np.uint8), np.ones((7, 7), np.uint8)) > 0
        return float((g.masks.argmax(0) != 0)[~near].mean())

    assert paper_called_ink(dim) < 0.01
    monkeypatch.setattr(paper, "PAPER_FLOOR", 0.0)  # as before: dim paper read as it is
    assert paper_called_ink(dim) > 0.2


def test_a_dark_page_is_still_refused_as_dark():
    dark = lamp(np.full((96, 96), 40, np.uint8), 0.3)
    with pytest.raises(VectoriseError, match="invert"):
        vectorise(dark, segmenter="classical")


def test_the_batched_op_segments_the_levelled_page(monkeypatch: pytest.MonkeyPatch):
    """`vectorise_batch` levels each page before its one forward pass, and segments a thick
    pen's page at the scale its graph stage reads it, so each request's graph stage finds its
    own probabilities and never segments again."""

    class Net:
        name = "seg"
        backend = "test"

        def predict_batch(self, grays):
            from daemon.vector.graph import binarise, classical_masks

            return [classical_masks(binarise(g), 3.0) for g in grays]

        def predict(self, gray):
            raise AssertionError("segmented again: the batch saw another page")

    monkeypatch.setattr(ops, "default_segmenter", lambda: Net())
    pages = [
        lamp(make_sample("hershey", "val", i, size=128, pen_width=3.0).image, 0.5, i)
        for i in range(2)
    ]
    thick = make_sample("kanjivg", "val", 1, size=256, pen_width=20.0).image
    jobs = [
        Job(f"j{i}", "vectorise", {}, {"image": p[:, :, None]})
        for i, p in enumerate([*pages, thick])
    ]
    *lit, marker = ops.vectorise_batch(jobs)
    for r in lit:
        assert not isinstance(r, Exception), r
        assert r.result["edges"]
        assert any("lighting was uneven" in w for w in r.result["info"]["warnings"])
    assert not isinstance(marker, Exception), marker
    assert marker.result["edges"] and marker.result["info"]["scale"] < 0.5


def test_the_cli_says_it_levelled_and_no_level_turns_it_off(tmp_path, capsys):
    import argparse

    from PIL import Image

    from daemon.vector.cli import register

    def cli(*argv: str) -> int:
        parser = argparse.ArgumentParser(prog="dhi")
        register(parser.add_subparsers(dest="command"))
        args = parser.parse_args(list(argv))
        return args.func(args)

    page = tmp_path / "lit.png"
    Image.fromarray(
        lamp(make_sample("hershey", "val", 1, size=256, pen_width=3.0).image, 0.3)
    ).save(page)
    common = ("vectorise", str(page), "--segmenter", "classical", "--json")
    assert cli(*common, str(tmp_path / "a.json")) == 0
    assert "lighting was uneven" in capsys.readouterr().err
    assert cli(*common, str(tmp_path / "b.json"), "--no-level") == 0
    assert "lighting was uneven" not in capsys.readouterr().err
