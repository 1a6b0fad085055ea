"""Blender side of the light-consistency probe: one cube, cylinder and sphere under set lights.

    blender -b --factory-startup -noaudio -P training/hatch/probe_blender.py -- JOB.json

Uses the SHAD3S scene code (`blender_scripts.scene`) unchanged, so the probe's passes are
rendered exactly like the training data; only the composite (one primitive), the camera
and the light directions are fixed instead of sampled. One `PROBE {json}` line per render.
"""

from __future__ import annotations

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from blender_scripts.grammar import Composite, Primitive, decode  # noqa: E402
from blender_scripts.job_io import JobChannel  # noqa: E402
from blender_scripts.scene import (  # noqa: E402
    build_composite,
    clear_solids,
    place_camera,
    place_sun,
    render_passes,
    setup_stage,
)

CHANNEL = JobChannel("PROBE", "probe_blender.py")
emit = CHANNEL.emit


def run(job: dict) -> None:
    stage = setup_stage(job["size"], job["samples"], job["line_px"], 1)
    for shape in job["shapes"]:
        prim = Primitive(0, shape["kind"], "+Z", tuple(shape["scale"]), (0.0, 0.0, 0.0))
        built = build_composite(Composite(decode("0"), [prim], 1, 0), stage.solids)
        height = built.stats["height"]
        cam = job["camera"]
        target = (0.0, 0.0, 0.45 * height)
        location = tuple(target[i] + cam["offset"][i] for i in range(3))
        place_camera(stage, location, target, cam["lens_mm"], cam["sensor_mm"])
        for case in shape["cases"]:
            place_sun(stage, case["light_world"])
            files = render_passes(stage, case["dir"])
            emit({"event": "render", "id": case["id"], "files": files, "stats": built.stats})
        clear_solids(stage)
    emit({"event": "done"})


if __name__ == "__main__":
    CHANNEL.main(run)
