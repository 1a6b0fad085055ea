"""Camera poses on a view sphere above the ground, and lights in the camera-relative frame.

Pure Python, shared by the Blender render script and the host side. Each pose is a pure
function of (scene seed, pose index), so a resumed run renders exactly the poses it skipped.
The light convention is `daemon.hatch.light` (azimuth 0° = camera right on the ground,
90° = away from the camera; elevation above the ground).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from blender_scripts.grammar import scene_rng
from daemon.hatch.light import light_vector_world


@dataclass(frozen=True)
class PoseConfig:
    polar_deg: tuple[float, float] = (30.0, 72.0)  # camera angle from the zenith
    distance: tuple[float, float] = (4.9, 5.9)
    lens_mm: float = 50.0
    sensor_mm: float = 36.0
    light_elevation_deg: tuple[float, float] = (20.0, 65.0)
    light_azimuth_deg: tuple[float, float] = (0.0, 360.0)


def _cross(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _unit(v: tuple[float, ...]) -> tuple[float, float, float]:
    n = math.sqrt(sum(c * c for c in v))
    return (v[0] / n, v[1] / n, v[2] / n)


@dataclass
class Pose:
    index: int
    camera_azimuth_deg: float
    camera_polar_deg: float
    distance: float
    target: tuple[float, float, float]
    location: tuple[float, float, float]
    right: tuple[float, float, float]  # the camera's right vector in the world (horizontal)
    lens_mm: float
    sensor_mm: float
    light_azimuth: float  # camera-relative, degrees (daemon.hatch.light)
    light_elevation: float
    light_world: tuple[float, float, float]  # unit vector towards the light

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def sample_pose(
    seed: int, pose_index: int, target_z: float, cfg: PoseConfig = PoseConfig()
) -> Pose:
    rng = scene_rng(seed, "pose", pose_index)
    phi = rng.uniform(0.0, 360.0)
    theta = rng.uniform(*cfg.polar_deg)
    dist = rng.uniform(*cfg.distance)
    light_az = rng.uniform(*cfg.light_azimuth_deg) % 360.0
    light_el = rng.uniform(*cfg.light_elevation_deg)
    p, t = math.radians(phi), math.radians(theta)
    target = (0.0, 0.0, float(target_z))
    loc = (
        target[0] + dist * math.sin(t) * math.cos(p),
        target[1] + dist * math.sin(t) * math.sin(p),
        target[2] + dist * math.cos(t),
    )
    forward = _unit(tuple(target[i] - loc[i] for i in range(3)))
    right = _unit(_cross(forward, (0.0, 0.0, 1.0)))
    return Pose(
        index=pose_index,
        camera_azimuth_deg=phi,
        camera_polar_deg=theta,
        distance=dist,
        target=target,
        location=loc,
        right=right,
        lens_mm=cfg.lens_mm,
        sensor_mm=cfg.sensor_mm,
        light_azimuth=light_az,
        light_elevation=light_el,
        light_world=light_vector_world(light_az, light_el, right),
    )
