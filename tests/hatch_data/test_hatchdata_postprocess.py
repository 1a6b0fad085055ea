"""Passes -> masks, tones and images, on hand-made passes (no Blender needed)."""

from __future__ import annotations

import numpy as np

from daemon.hatch.tam import load_texture_set
from training.hatch_data.postprocess import (
    OUTPUTS,
    Breakpoints,
    Passes,
    masks,
    sample_images,
    tone_map,
)


def _passes(size: int = 64) -> Passes:
    yy, xx = np.mgrid[0:size, 0:size]
    obj = (xx - 24) ** 2 + (yy - 28) ** 2 < 15**2
    index = np.where(obj, 1.0, 2.0).astype(np.float32)
    index[:4] = 0.0  # a strip of sky
    diffuse = np.where(obj, xx / size * 1.1, 0.7).astype(np.float32)  # a lit-to-shaded gradient
    diffuse[(xx > 40) & (yy > 30) & ~obj] = 0.0  # a cast shadow on the ground
    lines = np.zeros_like(diffuse)
    lines[28, 9:40] = 1.0
    return Passes(diffuse=diffuse, index=index, lines=lines)


def test_hatchdata_masks_partition_object() -> None:
    p = _passes()
    m = masks(p, light_z=0.7, bp=Breakpoints())
    total = m["hi"].astype(int) + m["mid"] + m["sha"]
    assert np.array_equal(total > 0, m["obj"]) and total.max() == 1
    assert m["hi"].any() and m["mid"].any() and m["sha"].any()
    assert m["shw"].any() and not (m["shw"] & m["obj"]).any()


def test_hatchdata_variants_change_the_sketch() -> None:
    p = _passes()
    m = masks(p, 0.7, Breakpoints())
    white = tone_map(m, "white", True)
    hatched = tone_map(m, "hatched", True)
    no_shadow = tone_map(m, "white", False)
    assert (white[~m["obj"] & ~m["shw"]] == 0).all() and (hatched[~m["obj"] & ~m["shw"]] == 1).all()
    assert (white[m["shw"]] == 4).all() and (no_shadow[m["shw"]] == 0).all()


def test_hatchdata_sample_images_are_grey_black_on_white() -> None:
    tex = load_texture_set("diagonal")
    imgs = sample_images(_passes(), 30.0, 45.0, 0.7, tex, (3, 4))
    assert set(imgs) == set(OUTPUTS)
    for name, img in imgs.items():
        assert img.shape == (64, 64) and img.dtype == np.uint8, name
    for name in ("hi", "mid", "sha", "shw"):
        assert set(np.unique(imgs[name])) <= {0, 255}
    assert imgs["cnt"][28, 20] == 0 and imgs["cnt"][50, 50] == 255
    assert imgs["sk"][28, 20] == 0  # the contour is inked into the sketch
    no_shadow = sample_images(_passes(), 30.0, 45.0, 0.7, tex, (3, 4), shadows=False)
    assert (no_shadow["shw"] == 255).all()
