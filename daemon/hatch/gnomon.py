"""The illumination hint (thesis §4.4, Fig. 4.5): a diffuse render of a canonical gnomon.

The gnomon is a wedge like a sundial's: a right-triangular prism standing on an infinite
ground, its tall end pointing away from the camera. It is seen from a fixed canonical
orthographic view whose right vector is world +X and which looks along +Y (tilted down), so
its camera-relative frame (right, away, up) is the world frame and a light given in
`daemon.hatch.light` angles lands on the gnomon exactly as it lands on a SHAD3S sample.

This module is the one description of the gnomon: `spec()` hands the same geometry, view
and tone curve to `blender_scripts/render_gnomon.py`, and the tests require the Blender render
and `render_gnomon` to agree (PSNR >= 30 dB). The renderer is an analytic ray caster: the
primary hits do not depend on the light, so they are cached per size, and each call only
shades faces and tests ground points against the wedge's shadow polygon.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np

from daemon.hatch.light import light_vector_camera

# ---- the canonical gnomon -----------------------------------------------------------------
HALF_THICKNESS = 0.16
TOE_Y, HEEL_Y, HEIGHT = -0.9, 0.9, 1.1
# The wedge is turned about the up axis so that the canonical view sees a side face as well as
# the sloped one (seen square-on, a fin shows only its edge).
WEDGE_YAW_DEG = -35.0


def _yaw(p: tuple[float, float, float]) -> tuple[float, float, float]:
    c, s = math.cos(math.radians(WEDGE_YAW_DEG)), math.sin(math.radians(WEDGE_YAW_DEG))
    return (c * p[0] - s * p[1], s * p[0] + c * p[1], p[2])


# Vertices: for each side x = ±HALF_THICKNESS, the toe (y=-0.9, z=0), heel foot, heel top.
VERTICES: tuple[tuple[float, float, float], ...] = tuple(
    _yaw((x, y, z))
    for x in (-HALF_THICKNESS, HALF_THICKNESS)
    for (y, z) in ((TOE_Y, 0.0), (HEEL_Y, 0.0), (HEEL_Y, HEIGHT))
)
_s = math.hypot(HEIGHT, HEEL_Y - TOE_Y)
_SLOPE = (0.0, -HEIGHT / _s, (HEEL_Y - TOE_Y) / _s)  # outward normal of the sloped face
# Planes n·p <= d bounding the wedge (outward normals), before the yaw.
_PLANES0 = (
    ((1.0, 0.0, 0.0), HALF_THICKNESS),
    ((-1.0, 0.0, 0.0), HALF_THICKNESS),
    ((0.0, 0.0, -1.0), 0.0),
    ((0.0, 1.0, 0.0), HEEL_Y),
    (_SLOPE, _SLOPE[1] * TOE_Y),
)
# A rotation about the origin keeps each plane's offset d.
PLANES: tuple[tuple[tuple[float, float, float], float], ...] = tuple(
    (_yaw(n), d)
    for n, d in _PLANES0  # type: ignore[arg-type]
)
# Triangles (indices into VERTICES), outward winding, for the Blender mesh.
FACES: tuple[tuple[int, ...], ...] = (
    (0, 2, 1),  # -X side
    (3, 4, 5),  # +X side
    (0, 1, 4, 3),  # bottom
    (1, 2, 5, 4),  # heel (+Y)
    (0, 3, 5, 2),  # sloped face
)
GROUND_ALBEDO = 0.72
WEDGE_ALBEDO = 1.0
AMBIENT = 0.12  # the tone curve lifts unlit surfaces off pure black, as paper would

# ---- the canonical view -------------------------------------------------------------------
VIEW_ELEVATION_DEG = 40.0
VIEW_TARGET = (0.0, 0.25, 0.3)
VIEW_DISTANCE = 10.0
ORTHO_SCALE = 3.6
SUPERSAMPLE = 2  # rays per pixel side (box filter), like Blender's BOX filter of width 1


def view_frame() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(camera position, right, up, forward) of the canonical orthographic view."""
    e = math.radians(VIEW_ELEVATION_DEG)
    back = np.array([0.0, -math.cos(e), math.sin(e)])
    forward = -back
    right = np.array([1.0, 0.0, 0.0])
    up = np.cross(right, forward)
    pos = np.asarray(VIEW_TARGET) + VIEW_DISTANCE * back
    return pos, right, up, forward


def tone(linear: np.ndarray) -> np.ndarray:
    """Linear diffuse (albedo·N·L·visibility, 0..1) -> the hint's 8-bit grey."""
    return np.clip(255.0 * (AMBIENT + (1.0 - AMBIENT) * linear) + 0.5, 0, 255).astype(np.uint8)


def spec() -> dict[str, Any]:
    """Everything Blender needs to render the same gnomon (JSON-ready)."""
    pos, right, up, forward = view_frame()
    return {
        "vertices": [list(v) for v in VERTICES],
        "faces": [list(f) for f in FACES],
        "ground_albedo": GROUND_ALBEDO,
        "wedge_albedo": WEDGE_ALBEDO,
        "camera_location": pos.tolist(),
        "camera_target": list(VIEW_TARGET),
        "ortho_scale": ORTHO_SCALE,
    }


@lru_cache(maxsize=8)
def _primary(size: int, ss: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per sub-sample: which surface the ray hits (0 = ground, 1.. = wedge plane + 1), and
    the ground hit points (flat indices, x, y) — all independent of the light."""
    pos, right, up, forward = view_frame()
    n = size * ss
    c = (np.arange(n) + 0.5) / n - 0.5
    u = c[None, :] * ORTHO_SCALE
    v = -c[:, None] * ORTHO_SCALE
    origins = pos[None, None, :] + u[..., None] * right + v[..., None] * up
    o = origins.reshape(-1, 3)
    t_in = np.full(o.shape[0], -np.inf)
    t_out = np.full(o.shape[0], np.inf)
    entry = np.full(o.shape[0], -1, np.int8)
    for k, (normal, d) in enumerate(PLANES):
        nv = np.asarray(normal)
        denom = float(nv @ forward)
        num = d - o @ nv
        if abs(denom) < 1e-12:
            outside = num < 0
            t_in[outside], t_out[outside] = np.inf, -np.inf
            continue
        t = num / denom
        if denom < 0:  # entering through this plane
            better = t > t_in
            t_in = np.where(better, t, t_in)
            entry = np.where(better, k, entry).astype(np.int8)
        else:
            t_out = np.minimum(t_out, t)
    hit_wedge = (t_in <= t_out) & (t_in > 0)
    surface = np.where(hit_wedge, entry + 1, 0).astype(np.int8)
    t_ground = -o[:, 2] / forward[2]
    ground_idx = np.flatnonzero(~hit_wedge)
    gp = o[ground_idx] + t_ground[ground_idx, None] * forward
    return surface, ground_idx, gp[:, :2].copy()


def _shadow_polygon(light: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise) of the wedge projected along the light onto z = 0."""
    lz = max(light[2], math.sin(math.radians(0.5)))  # grazing light: a long but finite shadow
    pts = [(x - z * light[0] / lz, y - z * light[1] / lz) for x, y, z in VERTICES]
    pts = sorted(set(pts))

    def cross(o: tuple, a: tuple, b: tuple) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple[float, float]] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def render_gnomon_linear(azimuth: float, elevation: float, size: int = 256) -> np.ndarray:
    """H x W float32 linear diffuse (albedo·N·L·visibility) of the gnomon, box-filtered."""
    if isinstance(size, bool) or not isinstance(size, int) or not 8 <= size <= 2048:
        raise ValueError(f"gnomon size must be an integer in [8, 2048] pixels, got {size!r}")
    light = np.asarray(light_vector_camera(azimuth, elevation))
    ss = SUPERSAMPLE
    surface, ground_idx, gxy = _primary(size, ss)
    face_shade = [WEDGE_ALBEDO * max(0.0, float(np.dot(n, light))) for n, _ in PLANES]
    lut = np.array([GROUND_ALBEDO * max(0.0, float(light[2])), *face_shade], np.float32)
    value = lut[surface]
    if light[2] > 0:
        poly = _shadow_polygon(light)
        lo, hi = poly.min(axis=0), poly.max(axis=0)
        box = (
            (gxy[:, 0] >= lo[0])
            & (gxy[:, 0] <= hi[0])
            & (gxy[:, 1] >= lo[1])
            & (gxy[:, 1] <= hi[1])
        )
        cand = np.flatnonzero(box)
        x, y = gxy[cand, 0], gxy[cand, 1]
        inside = np.ones(cand.size, bool)
        for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
            inside &= (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0]) >= 0
        value[ground_idx[cand[inside]]] = 0.0
    img = value.reshape(size, ss, size, ss).mean(axis=(1, 3))
    return img.astype(np.float32)


def render_gnomon(azimuth: float, elevation: float, size: int = 256) -> np.ndarray:
    """The illumination hint: H x W uint8 grey of the gnomon lit from (azimuth, elevation)."""
    return tone(render_gnomon_linear(azimuth, elevation, size))
