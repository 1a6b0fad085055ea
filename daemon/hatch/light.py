"""THE light convention of DHI, defined once (thesis §4.4: the illumination hint).

Every part of DHI that speaks of a light (the SHAD3S data synthesis, the gnomon hint, the
daemon's `gnomon` and `hatch` ops, the Tk applet, the CLI) uses these two angles, in degrees:

* **azimuth** is measured around the world up axis, counter-clockwise seen from above.
  0° points along the camera's right vector projected onto the ground plane, 90° points
  *away from the camera* (the horizontal part of the viewing direction), 180° to the camera's
  left and 270° towards the camera (the light is behind the viewer).
* **elevation** is the angle of the light above the ground plane: 0° grazes the ground,
  90° is straight overhead.

The light *direction* returned here is the unit vector from the surface **towards** the light
(the L of N·L). The camera-relative frame has x = camera right on the ground, y = away from the
camera on the ground, z = world up. Because lights are sampled in that frame, a hint means the
same thing whatever the camera pose.

Pure Python (math only) so that Blender's bundled interpreter, which has no numpy, imports it too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

Vec3 = tuple[float, float, float]

AZIMUTH_RANGE = (0.0, 360.0)
ELEVATION_RANGE = (0.0, 90.0)


def _normalise(v: Sequence[float]) -> Vec3:
    n = math.sqrt(sum(c * c for c in v))
    if n < 1e-12:
        raise ValueError(f"cannot normalise the zero vector {tuple(v)}")
    return (v[0] / n, v[1] / n, v[2] / n)


def check_angles(azimuth: float, elevation: float) -> tuple[float, float]:
    """Validated (azimuth mod 360, elevation); ValueError names the bad angle."""
    for name, value in (("azimuth", azimuth), ("elevation", elevation)):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"light {name} must be a number of degrees, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"light {name} must be finite, got {value}")
    if not ELEVATION_RANGE[0] <= elevation <= ELEVATION_RANGE[1]:
        raise ValueError(
            f"light elevation must be in [0, 90] degrees above the ground, got {elevation}"
        )
    return float(azimuth) % 360.0, float(elevation)


def light_vector_camera(azimuth: float, elevation: float) -> Vec3:
    """Unit vector towards the light in the camera-relative frame (right, away, up)."""
    az, el = check_angles(azimuth, elevation)
    a, e = math.radians(az), math.radians(el)
    return (math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e))


def ground_frame(camera_right: Sequence[float]) -> tuple[Vec3, Vec3, Vec3]:
    """The camera-relative frame (right, away, up) in world coordinates (world up = +Z).

    `camera_right` is the camera's right vector in the world; only its ground projection counts.
    """
    r = _normalise((camera_right[0], camera_right[1], 0.0))
    up = (0.0, 0.0, 1.0)
    away = (-r[1], r[0], 0.0)  # up × right: the camera looks along it, projected on the ground
    return r, away, up


def light_vector_world(azimuth: float, elevation: float, camera_right: Sequence[float]) -> Vec3:
    """Unit vector towards the light in world coordinates, for a camera with this right vector."""
    lx, ly, lz = light_vector_camera(azimuth, elevation)
    r, f, u = ground_frame(camera_right)
    return _normalise(tuple(lx * r[i] + ly * f[i] + lz * u[i] for i in range(3)))


def angles_from_camera_vector(v: Sequence[float]) -> tuple[float, float]:
    """(azimuth, elevation) in degrees of a camera-relative direction towards the light."""
    x, y, z = _normalise(v)
    el = math.degrees(math.asin(max(-1.0, min(1.0, z))))
    az = math.degrees(math.atan2(y, x)) % 360.0 if math.hypot(x, y) > 1e-12 else 0.0
    return az, el


def angles_from_world_vector(
    v: Sequence[float], camera_right: Sequence[float]
) -> tuple[float, float]:
    """Inverse of `light_vector_world`."""
    r, f, u = ground_frame(camera_right)
    w = _normalise(v)
    local = tuple(sum(w[i] * axis[i] for i in range(3)) for axis in (r, f, u))
    return angles_from_camera_vector(local)
