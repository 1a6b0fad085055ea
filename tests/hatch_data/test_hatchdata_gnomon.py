"""The numpy gnomon hint and the daemon's `gnomon` op."""

from __future__ import annotations

import numpy as np
import pytest

from daemon.hatch import gnomon_ops
from daemon.hatch.gnomon import render_gnomon, render_gnomon_linear
from daemon.ops import Job
from daemon.protocol import BadInput


def test_hatchdata_gnomon_shape_and_range() -> None:
    img = render_gnomon(300, 40, 96)  # front-right light: a bright face and a dark shadow
    assert img.shape == (96, 96) and img.dtype == np.uint8
    assert img.min() < 60 < 150 < img.max()


def _shadow_centroid_x(az: float) -> float:
    lin = render_gnomon_linear(az, 35, 128)
    lit = render_gnomon_linear(az, 90, 128)  # overhead sun: no shadow beyond the wedge
    shadow = (lin < 0.05) & (lit > 0.3)
    ys, xs = np.nonzero(shadow)
    assert xs.size > 50
    return float(xs.mean())


def test_hatchdata_gnomon_shadow_falls_away_from_light() -> None:
    # Light from the camera's right (0°) throws the shadow left, and from the left (180°) right.
    assert _shadow_centroid_x(0) < 64 < _shadow_centroid_x(180)


def test_hatchdata_gnomon_ground_brightness_follows_elevation() -> None:
    low, high = render_gnomon(0, 15, 64), render_gnomon(0, 75, 64)
    assert low[2, 2] < high[2, 2]  # the ground corner sees more light from a high sun


def test_hatchdata_gnomon_op() -> None:
    job = Job("1", "gnomon", {"azimuth": 400.0, "elevation": 30.0, "size": 64}, {})
    res = gnomon_ops.gnomon(job)
    ((name, buf),) = res.buffers
    assert name == "hint" and buf.shape == (64, 64, 1)
    assert np.array_equal(buf[:, :, 0], render_gnomon(40.0, 30.0, 64))
    assert res.result["azimuth"] == pytest.approx(40.0)


@pytest.mark.parametrize(
    "args,field",
    [
        ({"azimuth": 0, "elevation": 95}, "elevation"),
        ({"elevation": 30}, "azimuth"),
        ({"azimuth": 0, "elevation": 30, "size": 5000}, "size"),
        ({"azimuth": "x", "elevation": 3}, "azimuth"),
    ],
)
def test_hatchdata_gnomon_op_bad_input(args: dict, field: str) -> None:
    with pytest.raises(BadInput, match=field):
        gnomon_ops.gnomon(Job("1", "gnomon", args, {}))
