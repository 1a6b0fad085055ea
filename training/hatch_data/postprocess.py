"""Cycles passes -> the SHAD3S sample images, in numpy (thesis §4.4, Fig. 4.4).

Blender renders noise-free passes (direct diffuse from a hard sun = N·L with shadows, object
index, Freestyle lines); here they are thresholded into the highlight/midtone/shade masks and
the ground-shadow mask, cel-shaded into six tones and textured with the tonal art map.

Every output is 8-bit grey, black on white: a mask is black (0) where it holds.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from daemon.hatch.gnomon import GROUND_ALBEDO, render_gnomon, tone
from daemon.hatch.tam import BLACK, WHITE, tam_render

# 1: the first team training set (data/shad3s scenes 0-39); 2: object-rim pixels take their
# N·L from the interior, so no midtone slivers run along the silhouette.
POSTPROCESS_VERSION = 2
OUTPUTS = ("cnt", "ill", "hi", "mid", "sha", "shw", "dif", "sk")


@dataclass(frozen=True)
class Breakpoints:
    """N·L breakpoints of the six-tone cel shading on the object (§4.4.3)."""

    white: float = 0.92  # P >= white: pure paper (tone 0), part of the highlight mask
    highlight: float = 0.60  # P >= highlight: tone 1 (HI)
    midtone: float = 0.30  # P >= midtone: tone 2 (MID); below: tone 3 (SHA)
    shadow: float = 0.5  # ground darker than this fraction of the lit ground: shadow (tone 4)


@dataclass(frozen=True)
class Passes:
    diffuse: np.ndarray  # H x W float32: N·L·visibility (DiffDir of a sun of strength π)
    index: np.ndarray  # H x W float32: 0 sky, 1 solid, 2 ground
    lines: np.ndarray  # H x W float32: Freestyle line coverage 0..1


def _silhouette_fill(p: np.ndarray, obj: np.ndarray) -> np.ndarray:
    """On the object's rim, anti-aliasing mixes the object's N·L with the ground behind it;
    take those pixels' value from their interior neighbours (normalised 3x3 box filter)."""
    o8 = obj.astype(np.uint8)
    interior = cv2.erode(o8, np.ones((3, 3), np.uint8)).astype(np.float32)
    num = cv2.boxFilter(p * interior, -1, (3, 3), normalize=False)
    den = cv2.boxFilter(interior, -1, (3, 3), normalize=False)
    rim = obj & (interior == 0) & (den > 0)
    out = p.copy()
    out[rim] = num[rim] / den[rim]
    return out


def _snap_creases(p: np.ndarray, obj: np.ndarray, contrast: float = 0.08) -> np.ndarray:
    """A toggle filter: where faces of different N·L meet, anti-aliased pixels (half lit, half
    shaded) snap to the nearer of their neighbourhood's min and max (over object pixels), so no
    one-pixel "midtone" slivers run along creases; smooth shading (low contrast) is left alone."""
    k = np.ones((3, 3), np.uint8)
    lo = cv2.erode(np.where(obj, p, np.float32(1e6)).astype(np.float32), k)
    hi = cv2.dilate(np.where(obj, p, np.float32(-1e6)).astype(np.float32), k)
    edge = obj & (hi - lo > contrast)
    snapped = np.where(hi - p < p - lo, hi, lo)
    return np.where(edge, snapped, p).astype(np.float32)


def masks(passes: Passes, light_z: float, bp: Breakpoints) -> dict[str, np.ndarray]:
    """Boolean object/ground/mask arrays; hi, mid and sha partition the object exactly."""
    obj = np.abs(passes.index - 1.0) < 0.5
    ground = np.abs(passes.index - 2.0) < 0.5
    p = _silhouette_fill(np.ascontiguousarray(passes.diffuse, np.float32), obj)
    p = _snap_creases(p, obj)
    hi = obj & (p >= bp.highlight)
    mid = obj & (p >= bp.midtone) & ~hi
    sha = obj & ~hi & ~mid
    shw = ground & (p < bp.shadow * max(light_z, 1e-3))
    return {
        "obj": obj,
        "ground": ground,
        "hi": hi,
        "mid": mid,
        "sha": sha,
        "shw": shw,
        "white": obj & (p >= bp.white),
    }


def tone_map(m: dict[str, np.ndarray], background: str, shadows: bool) -> np.ndarray:
    """Six-tone index map: 0 paper .. 4 darkest texture, 5 ink."""
    t = np.full(m["obj"].shape, WHITE, np.uint8)
    if background == "hatched":
        t[~m["obj"]] = 1  # DM variant: the ground and sky carry the lightest hatching
    t[m["hi"]] = 1
    t[m["white"]] = WHITE
    t[m["mid"]] = 2
    t[m["sha"]] = 3
    if shadows:
        t[m["shw"]] = 4
    return t


def sample_images(
    passes: Passes,
    light_azimuth: float,
    light_elevation: float,
    light_z: float,
    textures: np.ndarray,
    offset: tuple[int, int],
    background: str = "white",
    shadows: bool = True,
    bp: Breakpoints = Breakpoints(),
) -> dict[str, np.ndarray]:
    """{name: H x W uint8} for the eight outputs of one sample."""
    m = masks(passes, light_z, bp)
    size = passes.index.shape[0]
    ink = np.clip(passes.lines, 0.0, 1.0)
    cnt = np.clip(255.0 * (1.0 - ink) + 0.5, 0, 255).astype(np.uint8)
    tones = tone_map(m, background, shadows)
    hatch = tam_render(tones, textures, offset).astype(np.float32)
    sk = np.clip(hatch * (1.0 - ink) + 0.5, 0, 255).astype(np.uint8)  # contours in the ink tone
    albedo = np.where(m["obj"], 1.0, GROUND_ALBEDO).astype(np.float32)
    dif = tone(np.clip(passes.diffuse, 0.0, 1.0) * albedo)
    dif[~(m["obj"] | m["ground"])] = 255
    shw = m["shw"] if shadows else np.zeros_like(m["shw"])

    def mask_png(b: np.ndarray) -> np.ndarray:
        return np.where(b, 0, 255).astype(np.uint8)

    return {
        "cnt": cnt,
        "ill": render_gnomon(light_azimuth, light_elevation, size),
        "hi": mask_png(m["hi"]),
        "mid": mask_png(m["mid"]),
        "sha": mask_png(m["sha"]),
        "shw": mask_png(shw),
        "dif": dif,
        "sk": sk,
    }


__all__ = ["BLACK", "OUTPUTS", "Breakpoints", "Passes", "masks", "sample_images", "tone_map"]
