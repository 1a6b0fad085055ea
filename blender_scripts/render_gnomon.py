"""Blender entry point: render the canonical gnomon hint for a list of lights.

    blender -b --factory-startup -noaudio -P blender_scripts/render_gnomon.py -- JOB.json

JOB.json holds `daemon.hatch.gnomon.spec()` (geometry, albedos, the orthographic view), the size,
the samples, the output folder and the lights as world unit vectors towards the light (for the
canonical view the camera-relative frame is the world frame). For each light the File Output
node writes DiffDir and DiffCol EXRs; the host multiplies them and applies the gnomon tone
curve, the same as the numpy renderer does.
"""

from __future__ import annotations

import math
import os
import sys

import bmesh  # type: ignore[import-not-found]
import bpy  # type: ignore[import-not-found]
from mathutils import Vector  # type: ignore[import-not-found]

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from blender_scripts.job_io import JobChannel  # noqa: E402
from blender_scripts.scene import exr_pass_output  # noqa: E402

CHANNEL = JobChannel("SHAD3S", "render_gnomon.py")
emit = CHANNEL.emit


def _material(name: str, albedo: float) -> bpy.types.Material:
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    bsdf = nt.nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (albedo, albedo, albedo, 1.0)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(bsdf.outputs[0], out.inputs["Surface"])
    return mat


def run(job: dict) -> None:
    spec = job["spec"]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    sc.render.engine = "CYCLES"
    sc.cycles.device = "CPU"
    sc.cycles.samples = job["samples"]
    sc.cycles.use_adaptive_sampling = False
    sc.cycles.use_denoising = False
    sc.cycles.max_bounces = 0
    sc.cycles.pixel_filter_type = "BOX"  # the numpy renderer box-filters its sub-samples
    sc.cycles.filter_width = 1.0
    sc.render.resolution_x = sc.render.resolution_y = job["size"]
    sc.render.resolution_percentage = 100
    sc.render.threads_mode = "FIXED"
    sc.render.threads = 1
    sc.frame_current = 1
    sc.world = bpy.data.worlds.new("black")
    sc.world.color = (0.0, 0.0, 0.0)

    me = bpy.data.meshes.new("gnomon")
    me.from_pydata([tuple(v) for v in spec["vertices"]], [], [tuple(f) for f in spec["faces"]])
    me.update()
    wedge = bpy.data.objects.new("gnomon", me)
    sc.collection.objects.link(wedge)
    me.materials.append(_material("wedge", spec["wedge_albedo"]))

    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=40.0)
    gme = bpy.data.meshes.new("ground")
    bm.to_mesh(gme)
    bm.free()
    ground = bpy.data.objects.new("ground", gme)
    sc.collection.objects.link(ground)
    gme.materials.append(_material("ground", spec["ground_albedo"]))

    sun_data = bpy.data.lights.new("sun", "SUN")
    sun_data.energy = math.pi  # DiffDir = N·L exactly
    sun_data.angle = 0.0
    sun = bpy.data.objects.new("sun", sun_data)
    sc.collection.objects.link(sun)

    cam_data = bpy.data.cameras.new("camera")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = spec["ortho_scale"]
    cam_data.clip_start, cam_data.clip_end = 0.1, 100.0
    cam = bpy.data.objects.new("camera", cam_data)
    sc.collection.objects.link(cam)
    sc.camera = cam
    cam.location = Vector(spec["camera_location"])
    cam.rotation_euler = (
        (Vector(spec["camera_target"]) - cam.location).to_track_quat("-Z", "Y").to_euler()
    )

    vl = sc.view_layers[0]
    vl.use_pass_diffuse_direct = True
    vl.use_pass_diffuse_color = True
    fo = exr_pass_output(sc, ("DiffDir", "DiffCol"))

    for k, light in enumerate(job["lights"]):
        out = os.path.join(job["out_dir"], f"light{k:03d}")
        os.makedirs(out, exist_ok=True)
        fo.base_path = out + "/"
        sun.rotation_euler = Vector(light).to_track_quat("Z", "Y").to_euler()
        bpy.ops.render.render(write_still=False)
        emit({"event": "gnomon", "index": k, "dir": out})
    emit({"event": "done"})


if __name__ == "__main__":
    CHANNEL.main(run)
