"""THE light convention (daemon/hatch/light.py)."""

from __future__ import annotations

import math

import pytest

from blender_scripts.cameras import sample_pose
from daemon.hatch.light import (
    angles_from_camera_vector,
    angles_from_world_vector,
    light_vector_camera,
    light_vector_world,
)


def test_hatchdata_light_axes() -> None:
    assert light_vector_camera(0, 0) == pytest.approx((1, 0, 0), abs=1e-12)  # camera right
    assert light_vector_camera(90, 0) == pytest.approx((0, 1, 0), abs=1e-12)  # away from camera
    assert light_vector_camera(270, 0) == pytest.approx((0, -1, 0), abs=1e-12)  # behind the viewer
    assert light_vector_camera(123, 90) == pytest.approx((0, 0, 1), abs=1e-12)


def test_hatchdata_light_world_follows_camera() -> None:
    # Azimuth 90° is the horizontal part of the viewing direction, 0° the right vector.
    pose = sample_pose(42, 0, 0.5)
    right = pose.right
    forward = tuple(pose.target[i] - pose.location[i] for i in range(3))
    lw = light_vector_world(90, 0, right)
    horiz = math.hypot(forward[0], forward[1])
    assert lw[0] * forward[0] / horiz + lw[1] * forward[1] / horiz == pytest.approx(1.0)
    assert light_vector_world(0, 0, right) == pytest.approx(right, abs=1e-12)
    assert pose.light_world == pytest.approx(
        light_vector_world(pose.light_azimuth, pose.light_elevation, right)
    )


@pytest.mark.parametrize("az,el", [(0, 10), (45, 30), (200, 60), (359, 5)])
def test_hatchdata_light_round_trip(az: float, el: float) -> None:
    assert angles_from_camera_vector(light_vector_camera(az, el)) == pytest.approx((az, el))
    right = (0.6, -0.8, 0.0)
    assert angles_from_world_vector(light_vector_world(az, el, right), right) == pytest.approx(
        (az, el)
    )


@pytest.mark.parametrize("el", [-1, 91, float("nan")])
def test_hatchdata_light_bad_elevation(el: float) -> None:
    with pytest.raises(ValueError, match="elevation"):
        light_vector_camera(0, el)
