"""The light-consistency score's conventions and its ceiling, on the committed probe set.

These pin the conventions the score rests on (the hint the model sees, the N·L it is
compared with, the image direction of the cast shadow) to `daemon/hatch/light.py`, and check
that the score can tell the right light from the wrong one and a light-blind hatching."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from daemon.hatch.gnomon import render_gnomon
from daemon.hatch.infer import texture_window
from daemon.hatch.light import light_vector_world
from daemon.hatch.tam import tam_render
from training.hatch import light_consistency as lc

CASES = [(s, a) for s in lc.SHAPES for a in lc.AZIMUTHS]


def folder(shape: str, az: int):
    return lc.PROBE_DIR / lc.case_id(shape, az)


@pytest.mark.parametrize(("shape", "az"), CASES)
def test_hatch_eval_probe_hint_and_light_follow_light_py(shape: str, az: int) -> None:
    f = folder(shape, az)
    meta = json.loads((f / "meta.json").read_text())
    # the probe camera looks along +Y: its right vector is +X (light.py's camera frame)
    assert np.allclose(meta["light_world"], light_vector_world(az, lc.ELEVATION, (1, 0, 0)))
    # the model is given exactly the hint the training data carries for this light
    assert np.array_equal(lc.read(f, "ill"), render_gnomon(az, lc.ELEVATION, 128))


@pytest.mark.parametrize("az", lc.AZIMUTHS)
def test_hatch_eval_target_is_the_analytic_n_dot_l_of_the_cube(az: int) -> None:
    """The cube shows its top (normal +Z) and its front (normal -Y, facing the camera)."""
    f = folder("cube", az)
    _, _, inside = lc.case_masks(f)
    target = lc.shading_target(f)[inside]
    e, a = math.radians(lc.ELEVATION), math.radians(az)
    top = 1.0 - math.sin(e)
    front = 1.0 - max(0.0, -math.cos(e) * math.sin(a))
    for want in (top, front):
        assert np.mean(np.abs(target - want) < 0.02) > 0.2, (az, want)


@pytest.mark.parametrize(("shape", "az"), CASES)
def test_hatch_eval_true_shadow_falls_away_from_the_light_in_the_image(shape: str, az: int) -> None:
    """Image x right, y down: a ground direction (gx, gy) (right, away) shows as
    (gx, -gy·cos(camera polar)); the shadow runs along -L's ground part. The shadow starts at
    the object's foot, below its centroid, so centroids are up to ~47° off that direction
    (symmetrically); a flipped axis or azimuth would be 90° or more off."""
    f = folder(shape, az)
    obj, _, _ = lc.case_masks(f)
    shw = (lc.read(f, "shw") < 128) & ~obj
    if shw.sum() < lc.MIN_SHADOW_PIXELS:
        assert az == 270  # only the light behind the viewer hides the shadow
        return
    v = lc.centroid(shw.astype(np.float32)) - lc.centroid(obj.astype(np.float32))
    a = math.radians(az)
    want = np.array([-math.cos(a), math.sin(a) * math.cos(math.radians(lc.CAMERA_POLAR_DEG))])
    cos = v @ want / (np.linalg.norm(v) * np.linalg.norm(want))
    assert math.degrees(math.acos(min(1.0, cos))) < 50


def test_hatch_eval_tones_reproduce_the_pipelines_sketch() -> None:
    for s, a in CASES:
        f = folder(s, a)
        diff = np.abs(lc.ground_truth_sketch(f).astype(int) - lc.read(f, "sk"))
        assert diff.max() <= 1, lc.case_id(s, a)


def test_hatch_eval_texture_origin_is_the_same_for_model_and_ground_truth() -> None:
    tex = lc.probe_textures(lc.TEXTURE, 128)
    for origin in lc.texture_origins(lc.TEXTURE, 128):
        window = texture_window(tex, 128, 128, np.random.default_rng(0), origin)
        tiled = tam_render(np.ones((128, 128), np.uint8), tex, origin)
        assert np.array_equal(window[0], tiled)


def test_hatch_eval_ground_truth_ceiling_and_baselines() -> None:
    refs = lc.reference_scores()
    gt, uniform, inflation = refs["ground_truth"], refs["uniform"], refs["inflation"]
    # the ground truth follows the light in every case that has shading to follow...
    scored = {k: c for k, c in gt["per_case"].items() if not c.get("flat")}
    assert len(scored) == 23 and min(c["correlation"] for c in scored.values()) > 0.2
    assert gt["mean_correlation"] > 0.6
    assert set(gt["per_shape_correlation"]) == set(lc.SHAPES)
    # ...and the one it draws in a single tone (lit from behind the viewer) is set aside
    assert gt["cases_flat"] == ["cube_az270"]
    # a light-blind hatching scores about nothing; one texture origin alone would be noisy
    assert abs(uniform["mean_correlation"]) < 0.15
    assert uniform["correlation_sd_over_origins"] > 0.05
    assert gt["mean_correlation"] > inflation["mean_correlation"] > uniform["mean_correlation"]


def test_hatch_eval_score_tells_the_lit_side_from_the_wrong_one() -> None:
    """The ground truth of the opposite light, drawn into each sphere case, scores far below
    the right one: the score is about where the light is, not about hatching density."""
    right, wrong = [], []
    for az in lc.AZIMUTHS:
        f = folder("sphere", az)
        opposite = lc.ground_truth_sketch(folder("sphere", (az + 180) % 360))
        right.append(lc.score_case(f, lc.ground_truth_sketch(f))["correlation"])
        wrong.append(lc.score_case(f, opposite)["correlation"])
    assert np.mean(right) - np.mean(wrong) > 0.6


def test_hatch_eval_baseline_rejects_unknown_kind() -> None:
    with pytest.raises(ValueError, match="unknown baseline"):
        lc.baseline_sketch(folder("cube", 0), "mystery")


def test_hatch_eval_mask_tones_read_as_shading() -> None:
    """A split model's masks are scored as a flat tone map: the ground-truth masks follow the
    light nearly perfectly, and each mask draws in its own tone, darker from hi to shw."""
    masks = np.zeros((4, 2, 4), np.float32)
    for k in range(4):
        masks[k, :, k] = 1.0
    grey = lc.mask_tone_sketch(masks)
    assert (np.diff(grey[0].astype(int)) < 0).all() and grey[0, 3] == 0
    from daemon.models.hatch_nets import MASKS

    for az in (0, 90):
        f = folder("sphere", az)
        true = np.stack([(lc.read(f, m) < 128).astype(np.float32) for m in MASKS])
        assert lc.score_case(f, lc.mask_tone_sketch(true))["correlation"] > 0.9
