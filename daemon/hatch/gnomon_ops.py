"""Daemon op `gnomon {azimuth, elevation, size}`: the illumination hint for a light.

The Tk applet calls it for its live preview; the image is the same one `dhi synth` writes as
`ill.png`, so what the artist sees is what the hatching model was trained on.
"""

from __future__ import annotations

from daemon.hatch.gnomon import render_gnomon
from daemon.ops import Job, Result, arg_float, arg_int, register


@register(
    "gnomon",
    'the illumination hint: {"azimuth": deg, "elevation": deg 0..90, "size": px} -> buffer "hint"',
)
def gnomon(job: Job) -> Result:
    azimuth = arg_float(job.args, "azimuth", lo=-3600.0, hi=3600.0)
    elevation = arg_float(job.args, "elevation", lo=0.0, hi=90.0)
    size = arg_int(job.args, "size", 256, lo=16, hi=1024)
    img = render_gnomon(azimuth, elevation, size)
    return Result(
        {
            "azimuth": azimuth % 360.0,
            "elevation": elevation,
            "size": size,
            "convention": "azimuth about world up: 0 = camera right, 90 = away from the camera",
        },
        [("hint", img[:, :, None])],
    )
