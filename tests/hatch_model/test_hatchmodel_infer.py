"""Canvas preparation, tiling and mapping back (daemon/hatch/infer.py) with real networks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from daemon.hatch import infer
from daemon.hatch.gnomon import render_gnomon
from daemon.hatch.infer import (
    Framing,
    HatchInputError,
    HatchModel,
    blend_window,
    frame_for,
    hatch_canvas,
    infer_working,
    ink_bbox,
    ink_of,
    scale_texture,
    tile_starts,
)
from daemon.models.hatch_nets import HatchNetConfig, build_generator


def local_model(size: int = 64, head: str = "direct") -> HatchModel:
    """A real (untrained) generator with a small receptive field, so that tiling must
    reproduce the one-pass result wherever the blend gives a tile its full weight."""
    torch.manual_seed(0)
    cfg = HatchNetConfig(variant="dm", ngf=8, depth=2, n_dropout=0, head=head)
    return HatchModel(build_generator(cfg), cfg, {"input_size": size, "net": cfg.as_dict()})


def drawing(h: int, w: int) -> np.ndarray:
    grey = np.full((h, w), 255, np.uint8)
    cv2.circle(grey, (w // 2, h // 2), max(3, min(h, w) // 4), 0, 2)
    return grey


TEX = np.random.default_rng(0).integers(0, 256, (4, 96, 96)).astype(np.uint8)


def hint(size: int) -> np.ndarray:
    return render_gnomon(135.0, 40.0, size=size)


@pytest.mark.parametrize("head", ["direct", "tam"])
@pytest.mark.parametrize("shape", [(64, 64), (123, 457), (300, 200), (37, 5), (1, 1)])
def test_hatchmodel_layer_is_exactly_canvas_size(shape: tuple[int, int], head: str) -> None:
    grey = drawing(*shape)
    res = hatch_canvas(local_model(head=head), grey, hint, TEX, seed=3)
    assert res.layer.shape == (*shape, 4) and res.layer.dtype == np.uint8
    assert res.sketch.shape == shape
    assert (res.layer[:, :, :3] == 0).all()  # black ink; alpha carries the hatching


@pytest.mark.parametrize("shape", [(1, 1), (3, 3), (64, 64)])
def test_hatchmodel_a_drawing_of_one_dark_pixel_is_hatched(shape: tuple[int, int]) -> None:
    """A frame a few pixels across puts the default texture scale below its range: it is
    clipped, not an error about `texture_scale`, which the caller never set."""
    grey = np.full(shape, 255, np.uint8)
    grey[shape[0] // 2, shape[1] // 2] = 0
    res = hatch_canvas(local_model(head="tam"), grey, hint, TEX, seed=1)
    assert res.layer.shape == (*shape, 4) and res.info["empty"] is False
    with pytest.raises(HatchInputError, match="texture_scale must be in"):
        hatch_canvas(local_model(head="tam"), grey, hint, TEX, seed=1, texture_scale=0.01)


def test_hatchmodel_empty_canvas_gives_empty_layer() -> None:
    res = hatch_canvas(local_model(), np.full((50, 70), 255, np.uint8), hint, TEX)
    assert res.info["empty"] is True
    assert res.layer.shape == (50, 70, 4) and not res.layer.any()


def test_hatchmodel_a_canvas_mostly_inked_hatches_with_a_warning() -> None:
    # Light lines on a dark page (or a filled photo) still give a layer, but the user hears why
    # it is meaningless and what to do; a contour drawing gets no warning.
    dark = 255 - drawing(96, 96)
    res = hatch_canvas(local_model(), dark, hint, TEX, seed=1)
    assert res.layer.shape == (96, 96, 4)
    assert len(res.info["warnings"]) == 1 and "invert the layer" in res.info["warnings"][0]
    assert hatch_canvas(local_model(), drawing(96, 96), hint, TEX, seed=1).info["warnings"] == []


def test_hatchmodel_a_lamp_lit_scan_is_levelled_first(monkeypatch: pytest.MonkeyPatch) -> None:
    # A scanned contour drawing darkening towards one side: the shade is divided out, so the
    # frame is fitted to the drawn circle, not to the page, and the user hears about it.
    grey = drawing(160, 160)
    fall = 1.0 - 0.5 * np.linspace(0.0, 1.0, 160, dtype=np.float32)[None, :]
    lit = np.clip(grey * fall, 0, 255).astype(np.uint8)
    clean = hatch_canvas(local_model(), grey, hint, TEX, seed=1)
    res = hatch_canvas(local_model(), lit, hint, TEX, seed=1)
    assert res.info["bbox"] == clean.info["bbox"]
    assert any("lighting was uneven" in w for w in res.info["warnings"])
    monkeypatch.setattr(infer, "level_paper", lambda g: (g, 0.0))
    raw = hatch_canvas(local_model(), lit, hint, TEX, seed=1)
    assert raw.info["bbox"] != clean.info["bbox"]  # the shaded half passed for ink


def test_hatchmodel_lines_are_removed_from_the_layer() -> None:
    grey = drawing(128, 128)
    res = hatch_canvas(local_model(), grey, hint, TEX, seed=None)
    lines = ink_of(grey) > 0.25
    assert (res.layer[:, :, 3][lines] == 0).all()
    kept = hatch_canvas(local_model(), grey, hint, TEX, seed=None, keep_lines=True)
    assert kept.layer[:, :, 3].sum() >= res.layer[:, :, 3].sum()


def test_hatchmodel_framing_keeps_aspect_and_centres_the_box() -> None:
    box = (10, 50, 100, 300)  # 40 tall, 200 wide
    f = frame_for(box, Framing(fill=0.5))
    assert f.side == 400  # the long side / fill, square
    assert abs((f.y0 + f.side / 2) - 30) <= 1 and abs((f.x0 + f.side / 2) - 200) <= 1
    assert ink_bbox(np.zeros((5, 5), np.float32)) is None


def test_hatchmodel_tiles_cover_with_overlap() -> None:
    for length, tile, overlap in ((256, 64, 16), (300, 64, 16), (64, 64, 16), (65, 64, 16)):
        starts = tile_starts(length, tile, overlap)
        assert starts[0] == 0 and starts[-1] + tile == max(length, tile)
        assert all(b - a <= tile - overlap for a, b in zip(starts, starts[1:], strict=False))
    w = blend_window(64, 16)
    assert w.max() == pytest.approx(1.0) and w.min() > 0


def test_hatchmodel_tiling_has_no_seams() -> None:
    model = local_model(64)
    rng = np.random.default_rng(1)
    cnt = drawing(200, 200)
    tex = rng.integers(0, 256, (4, 200, 200)).astype(np.uint8)
    ill = hint(64)
    whole = infer_working(model, cnt, ill, tex, None, tile=256)["sketch"][0]
    tiled = infer_working(model, cnt, ill, tex, None, tile=64, overlap=24)["sketch"][0]
    # Same result as one pass (the receptive field is small, the blend hides tile borders)
    assert np.abs(whole - tiled).max() < 0.05
    # and no step at the tile borders: jumps across them are like jumps anywhere else
    starts = tile_starts(200, 64, 24)
    borders = sorted({s + 64 for s in starts[:-1]} | {s for s in starts[1:]})
    step = np.abs(np.diff(tiled, axis=1))
    ref = np.abs(np.diff(whole, axis=1))
    for b in borders:
        assert step[:, b - 1].mean() <= 1.2 * ref[:, b - 1].mean() + 1e-3


def test_hatchmodel_large_resolution_is_tiled_and_sized_back() -> None:
    grey = drawing(500, 380)
    res = hatch_canvas(local_model(64), grey, hint, TEX, seed=1, resolution=160)
    assert res.info["tiles"] > 1 and res.layer.shape == (500, 380, 4)


def test_hatchmodel_bad_pipeline_inputs() -> None:
    model = local_model()
    with pytest.raises(HatchInputError, match="H x W uint8"):
        hatch_canvas(model, np.zeros((5, 5, 3), np.uint8), hint, TEX)
    with pytest.raises(HatchInputError, match="resolution"):
        hatch_canvas(model, drawing(64, 64), hint, TEX, resolution=5000)
    with pytest.raises(HatchInputError, match="4 tone images"):
        hatch_canvas(model, drawing(64, 64), hint, TEX[:3])
    with pytest.raises(HatchInputError, match="masks"):
        hatch_canvas(model, drawing(64, 64), hint, TEX, want_masks=True)


def test_hatchmodel_tam_tones_are_rendered_at_canvas_resolution() -> None:
    grey = drawing(400, 400)
    model = local_model(head="tam")
    fine = hatch_canvas(model, grey, hint, TEX, seed=1, texture_scale=1.0)
    coarse = hatch_canvas(model, grey, hint, TEX, seed=1, texture_scale=4.0)
    assert fine.layer.shape == coarse.layer.shape == (400, 400, 4)

    # finer strokes: more alternation between ink and paper along the rows
    def edges(layer: np.ndarray) -> float:
        return float(np.abs(np.diff(layer[:, :, 3].astype(np.float32), axis=1)).mean())

    assert edges(fine.layer) > edges(coarse.layer)
    with pytest.raises(HatchInputError, match="texture_scale"):
        hatch_canvas(model, grey, hint, TEX, texture_scale=100.0)


def test_hatchmodel_rescaled_read_only_textures_are_reused_and_identical() -> None:
    """The daemon's bundled sets are read-only, so their rescaled copy is kept per size; a
    writable set may change between calls, so it is rescaled every time."""
    infer.clear_texture_cache()
    frozen = TEX.copy()
    frozen.setflags(write=False)
    first = scale_texture(frozen, 0.8125)
    again = scale_texture(frozen, 0.8125)
    assert again is first and not first.flags.writeable
    writable = TEX.copy()
    fresh = scale_texture(writable, 0.8125)
    np.testing.assert_array_equal(fresh, first)  # same pixels either way
    writable[:] = 0
    assert scale_texture(writable, 0.8125).max() == 0  # no stale copy for a writable set
    big = np.zeros((4, 512, 512), np.uint8)
    big.setflags(write=False)
    for k in range(40):  # bounded in bytes; a copy above a quarter of the budget is not kept
        scale_texture(big, 1.5 + 0.05 * k)
    assert 0 < sum(v.nbytes for _, v in infer._SCALED.values()) <= infer._SCALED_BYTES
    scale_texture(big, 8.0)
    assert not any(v.shape[1] == 4096 for _, v in infer._SCALED.values())
    # through the pipeline, a read-only texture gives exactly the writable one's result
    grey, model = drawing(200, 260), local_model(head="tam")
    a = hatch_canvas(model, grey, hint, frozen, seed=3)
    b = hatch_canvas(model, grey, hint, TEX.copy(), seed=3)
    np.testing.assert_array_equal(a.layer, b.layer)


@pytest.mark.parametrize("head", ["direct", "tam"])
def test_hatchmodel_elongated_canvas_maps_back_without_its_whole_frame(
    head: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A panorama or a strip frames its ink in a square far larger than the canvas (here
    about 10,800² for a 40 x 6,000 canvas): only the frame's visible part is ever built, so the
    memory follows the canvas, and the layer matches what the whole frame would give."""
    import tracemalloc

    grey = np.full((40, 6000), 255, np.uint8)
    cv2.line(grey, (20, 30), (5980, 10), 0, 3)
    model = local_model(head=head)
    frame = frame_for(ink_bbox(ink_of(grey)), model.framing)
    assert frame.huge(*grey.shape) and frame.side**2 * 4 > 400e6  # one float copy: 0.4 GB+
    tracemalloc.start()
    res = hatch_canvas(model, grey, hint, TEX, seed=3)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert res.layer.shape == (40, 6000, 4) and peak < 150e6, peak
    monkeypatch.setattr(infer, "HUGE_FRAME_PIXELS", 10**12)  # force the whole frame
    whole = hatch_canvas(model, grey, hint, TEX, seed=3)
    diff = np.abs(res.layer[:, :, 3].astype(int) - whole.layer[:, :, 3])
    assert (
        diff.mean() < 1.0 and np.mean(diff > 8) < 0.01
    )  # the contour's downscale differs by ≤ 2 levels
