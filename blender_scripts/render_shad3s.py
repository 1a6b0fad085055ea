"""Blender entry point: build SHAD3S scenes and render their passes.

    blender -b --factory-startup -noaudio -P blender_scripts/render_shad3s.py -- JOB.json

JOB.json (written by training.hatch_data.synth) lists scenes with their seeds and the poses to
render. For each pose the File Output node writes DiffDir/IndexOB/Freestyle EXRs into the
pose's work folder, and one line `SHAD3S {json}` goes to stdout so the host can post-process it
while Blender renders the next one. Rejected composites are reported with their reason and
resampled with the next attempt number, deterministically.
"""

from __future__ import annotations

import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import bpy  # type: ignore[import-not-found]  # noqa: E402

from blender_scripts.cameras import PoseConfig, sample_pose  # noqa: E402
from blender_scripts.grammar import Composite, GrammarConfig, sample_composite, scene_rng  # noqa: E402
from blender_scripts.job_io import JobChannel  # noqa: E402
from blender_scripts.scene import (  # noqa: E402
    Degenerate,
    build_composite,
    clear_solids,
    place_camera,
    place_sun,
    render_passes,
    setup_stage,
)

CHANNEL = JobChannel("SHAD3S", "render_shad3s.py")
emit = CHANNEL.emit


def run(job: dict) -> None:
    stage = setup_stage(job["size"], job["samples"], job["line_px"], job.get("threads", 1))
    pose_cfg = PoseConfig(
        **{k: tuple(v) if isinstance(v, list) else v for k, v in job["pose"].items()}
    )
    emit({"event": "ready", "blender": bpy.app.version_string})
    for spec in job["scenes"]:
        cfg = GrammarConfig(
            **{k: tuple(v) if isinstance(v, list) else v for k, v in spec["grammar"].items()}
        )
        seed = spec["seed"]
        built = None
        rejects = []
        forced = spec.get("composite")  # re-render a recorded composite (meta.json "csg")
        for attempt in range(1 if forced else job["max_attempts"]):
            comp = (
                Composite.from_json(forced)
                if forced
                else sample_composite(scene_rng(seed, "composite", attempt), cfg)
            )
            try:
                built = build_composite(comp, stage.solids)
                break
            except Degenerate as exc:
                rejects.append({"attempt": attempt, "prefix": comp.prefix, "reason": str(exc)})
                emit(
                    {
                        "event": "reject",
                        "scene": spec["key"],
                        "attempt": attempt,
                        "prefix": comp.prefix,
                        "reason": str(exc),
                    }
                )
                clear_solids(stage)
        if built is None:
            emit({"event": "scene_failed", "scene": spec["key"], "rejects": rejects})
            continue
        scene_meta = {
            "composite": comp.to_json(),
            "attempt": attempt,
            "rejects": rejects,
            "stats": built.stats,
            "build_s": built.build_s,
            "boolean_s": built.boolean_s,
        }
        target_z = 0.45 * built.stats["height"]
        for pose_index, out_dir in spec["poses"]:
            pose = sample_pose(seed, pose_index, target_z, pose_cfg)
            place_camera(stage, pose.location, pose.target, pose.lens_mm, pose.sensor_mm)
            place_sun(stage, pose.light_world)
            t0 = time.perf_counter()
            files = render_passes(stage, out_dir)
            emit(
                {
                    "event": "pose",
                    "scene": spec["key"],
                    "pose": pose.to_json(),
                    "dir": out_dir,
                    "files": files,
                    "render_s": time.perf_counter() - t0,
                    **scene_meta,
                }
            )
        clear_solids(stage)
    emit({"event": "done"})


if __name__ == "__main__":
    CHANNEL.main(run)
