"""The Blender side of SHAD3S: primitives, exact booleans, the render setup (needs bpy).

Everything is baked into world-space mesh data (objects stay at the identity), so the boolean
modifier, the degeneracy checks and the normalisation all see the same coordinates.
Tested against Debian 12's Blender 3.4 (Cycles on the CPU, Freestyle as a render pass).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass

import bmesh  # type: ignore[import-not-found]
import bpy  # type: ignore[import-not-found]
from mathutils import Matrix, Vector  # type: ignore[import-not-found]

from blender_scripts.grammar import DIFFERENCE, Composite, Primitive, Tree

SOLID_INDEX = 1  # object-index pass values: 0 = sky, 1 = the solid, 2 = the ground
GROUND_INDEX = 2
NORMALISED_SIZE = 2.0  # the composite's largest extent after normalisation (world units)
MIN_EXTENT = 0.05  # before normalisation: smaller composites are "tiny"
MIN_VOLUME_FRACTION = 0.02  # volume / bounding-box volume below this is a sliver, "tiny"

# Smooth curved primitives, keep creases: faces meeting at more than this stay sharp.
AUTO_SMOOTH_DEG = 40.0
SEGMENTS = 32


class Degenerate(Exception):
    """A composite rejected for a stated reason (empty, tiny or non-manifold)."""


_ORIENT = {
    "+Z": Matrix.Identity(3),
    "-Z": Matrix.Rotation(math.pi, 3, "X"),
    "+X": Matrix.Rotation(math.pi / 2, 3, "Y"),
    "-X": Matrix.Rotation(-math.pi / 2, 3, "Y"),
    "+Y": Matrix.Rotation(-math.pi / 2, 3, "X"),
    "-Y": Matrix.Rotation(math.pi / 2, 3, "X"),
}


def _unit_solid(bm: bmesh.types.BMesh, kind: str) -> None:
    """The primitive inside [-0.5, 0.5]³ with its axis (apex, if any) along +Z."""
    if kind == "cube":
        bmesh.ops.create_cube(bm, size=1.0)
    elif kind == "sphere":
        bmesh.ops.create_uvsphere(bm, u_segments=SEGMENTS, v_segments=SEGMENTS // 2, radius=0.5)
    else:
        segments, r2 = {
            "cylinder": (SEGMENTS, 0.5),
            "prism": (3, 0.5),
            "pyramid": (4, 0.0),
            "cone": (SEGMENTS, 0.0),
        }[kind]
        # A 4-sided cone is a pyramid; radius 0.5*sqrt(2) puts its base corners on the unit square.
        r1 = 0.5 * math.sqrt(2.0) if kind == "pyramid" else 0.5
        bmesh.ops.create_cone(
            bm,
            cap_ends=True,
            cap_tris=False,
            segments=segments,
            radius1=r1,
            radius2=r2 * (r1 / 0.5),
            depth=1.0,
        )
        if kind == "pyramid":
            bmesh.ops.rotate(
                bm, verts=bm.verts, cent=(0, 0, 0), matrix=Matrix.Rotation(math.pi / 4, 3, "Z")
            )
    bmesh.ops.remove_doubles(bm, verts=bm.verts, dist=1e-6)


def primitive_matrix(p: Primitive) -> Matrix:
    """world = t + M·R·S·local (M mirrors the clone of a symmetric pair)."""
    s = Matrix.Diagonal(Vector(p.scale))
    m = Matrix.Identity(3)
    t = Vector(p.translation)
    if p.mirror_axis is not None:
        k = "XYZ".index(p.mirror_axis)
        m[k][k] = -1.0
        # The clone's translation already sits at centre - r: mirror its geometry in place.
    lin = m @ _ORIENT[p.orientation] @ s
    out = lin.to_4x4()
    out.translation = t
    return out


def _new_object(
    name: str, bm: bmesh.types.BMesh, collection: bpy.types.Collection
) -> bpy.types.Object:
    me = bpy.data.meshes.new(name)
    bm.to_mesh(me)
    ob = bpy.data.objects.new(name, me)
    collection.objects.link(ob)
    return ob


def make_primitive(p: Primitive, collection: bpy.types.Collection) -> bpy.types.Object:
    bm = bmesh.new()
    _unit_solid(bm, p.kind)
    mat = primitive_matrix(p)
    bmesh.ops.transform(bm, matrix=mat, verts=bm.verts)
    if mat.to_3x3().determinant() < 0:  # a mirror turns the faces inside out
        bmesh.ops.reverse_faces(bm, faces=bm.faces)
    ob = _new_object(f"prim{p.index}", bm, collection)
    bm.free()
    return ob


def _apply_boolean(left: bpy.types.Object, right: bpy.types.Object, op: str) -> None:
    mod = left.modifiers.new("csg", "BOOLEAN")
    mod.operation = "DIFFERENCE" if op == DIFFERENCE else "UNION"
    mod.solver = "EXACT"
    mod.object = right
    dg = bpy.context.evaluated_depsgraph_get()
    dg.update()
    mesh = bpy.data.meshes.new_from_object(left.evaluated_get(dg))
    old = left.data
    left.modifiers.remove(mod)
    left.data = mesh
    bpy.data.meshes.remove(old)
    _remove_object(right)


def _remove_object(ob: bpy.types.Object) -> None:
    me = ob.data
    bpy.data.objects.remove(ob, do_unlink=True)
    if me is not None and me.users == 0:
        bpy.data.meshes.remove(me)


def evaluate_tree(tree: Tree, objects: dict[int, bpy.types.Object]) -> bpy.types.Object:
    if isinstance(tree, int):
        return objects[tree]
    op, a, b = tree
    left = evaluate_tree(a, objects)
    right = evaluate_tree(b, objects)
    _apply_boolean(left, right, op)
    return left


def check_and_normalise(ob: bpy.types.Object) -> dict[str, float]:
    """Reject empty, tiny or non-manifold results; else centre in xy, base at z=0, scale."""
    bm = bmesh.new()
    bm.from_mesh(ob.data)
    try:
        if len(bm.faces) == 0 or len(bm.verts) < 4:
            raise Degenerate("empty: the booleans left no faces")
        bad_edges = sum(1 for e in bm.edges if not e.is_manifold)
        if bad_edges:
            raise Degenerate(f"non-manifold: {bad_edges} edges are not shared by exactly two faces")
        lo = Vector([min(v.co[i] for v in bm.verts) for i in range(3)])
        hi = Vector([max(v.co[i] for v in bm.verts) for i in range(3)])
        ext = hi - lo
        volume = abs(bm.calc_volume(signed=True))
        if max(ext) < MIN_EXTENT:
            raise Degenerate(f"tiny: the largest extent is {max(ext):.4f} < {MIN_EXTENT}")
        box = max(ext.x * ext.y * ext.z, 1e-12)
        if volume < MIN_VOLUME_FRACTION * box:
            raise Degenerate(
                f"tiny: volume {volume:.4g} is {volume / box:.3%} of its bounding box "
                f"(< {MIN_VOLUME_FRACTION:.0%}), a sliver"
            )
        s = NORMALISED_SIZE / max(ext)
        centre = Vector(((lo.x + hi.x) / 2, (lo.y + hi.y) / 2, lo.z))
        mat = Matrix.Diagonal(Vector((s, s, s, 1.0))) @ Matrix.Translation(-centre)
        bmesh.ops.transform(bm, matrix=mat, verts=bm.verts)
        bm.to_mesh(ob.data)
        return {
            "faces": len(bm.faces),
            "volume": volume * s**3,
            "height": ext.z * s,
            "extent": [ext.x * s, ext.y * s, ext.z * s],
        }
    finally:
        bm.free()


@dataclass
class BuildResult:
    obj: bpy.types.Object
    stats: dict[str, float]
    build_s: float
    boolean_s: float


def build_composite(comp: Composite, collection: bpy.types.Collection) -> BuildResult:
    t0 = time.perf_counter()
    objects = {p.index: make_primitive(p, collection) for p in comp.primitives}
    t1 = time.perf_counter()
    try:
        result = evaluate_tree(comp.tree, objects)
    except Exception:
        for ob in list(collection.objects):
            _remove_object(ob)
        raise
    try:
        stats = check_and_normalise(result)
    except Degenerate:
        _remove_object(result)
        raise
    t2 = time.perf_counter()
    result.name = "solid"
    result.pass_index = SOLID_INDEX
    me = result.data
    me.use_auto_smooth = True
    me.auto_smooth_angle = math.radians(AUTO_SMOOTH_DEG)
    for poly in me.polygons:
        poly.use_smooth = True
    return BuildResult(result, stats, t1 - t0, t2 - t1)


# ---- the render setup -------------------------------------------------------------------------

PASSES = ("DiffDir", "IndexOB", "Freestyle")


@dataclass
class Stage:
    scene: bpy.types.Scene
    solids: bpy.types.Collection
    camera: bpy.types.Object
    sun: bpy.types.Object
    output: bpy.types.Node
    material: bpy.types.Material


def _diffuse_material(name: str) -> bpy.types.Material:
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    bsdf = nt.nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(bsdf.outputs[0], out.inputs["Surface"])
    return mat


def setup_stage(size: int, samples: int, line_px: float, threads: int = 1) -> Stage:
    """An empty world with a ground, a sun, a camera, Cycles passes and Freestyle contours."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    sc.render.engine = "CYCLES"
    sc.cycles.device = "CPU"
    sc.cycles.samples = samples
    sc.cycles.use_adaptive_sampling = False
    sc.cycles.use_denoising = False
    sc.cycles.max_bounces = 0  # direct light only: the passes are noise-free N·L with shadows
    sc.cycles.diffuse_bounces = 0
    sc.cycles.caustics_reflective = sc.cycles.caustics_refractive = False
    sc.cycles.seed = 0
    sc.cycles.pixel_filter_type = "BLACKMAN_HARRIS"
    sc.cycles.filter_width = 1.5
    sc.render.resolution_x = sc.render.resolution_y = size
    sc.render.resolution_percentage = 100
    sc.render.threads_mode = "FIXED"
    sc.render.threads = max(1, threads)
    sc.render.use_persistent_data = True
    sc.render.film_transparent = False
    sc.frame_current = 1
    sc.world = bpy.data.worlds.new("black")
    sc.world.color = (0.0, 0.0, 0.0)

    mat = _diffuse_material("diffuse")
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=20.0)
    ground = _new_object("ground", bm, sc.collection)
    bm.free()
    ground.pass_index = GROUND_INDEX
    ground.data.materials.append(mat)

    solids = bpy.data.collections.new("SOLID")
    sc.collection.children.link(solids)

    sun_data = bpy.data.lights.new("sun", "SUN")
    # Cycles reads DiffDir = strength·N·L/π for a sun; strength π makes the pass exactly N·L.
    sun_data.energy = math.pi
    sun_data.angle = 0.0  # hard shadows: the shadow mask is a clean threshold
    sun = bpy.data.objects.new("sun", sun_data)
    sc.collection.objects.link(sun)

    cam_data = bpy.data.cameras.new("camera")
    cam = bpy.data.objects.new("camera", cam_data)
    sc.collection.objects.link(cam)
    sc.camera = cam

    vl = sc.view_layers[0]
    vl.use_pass_diffuse_direct = True
    vl.use_pass_object_index = True
    sc.render.use_freestyle = True
    sc.render.line_thickness_mode = "ABSOLUTE"
    sc.render.line_thickness = line_px
    fs = vl.freestyle_settings
    fs.as_render_pass = True
    fs.crease_angle = math.radians(134.43)
    ls = fs.linesets[0] if len(fs.linesets) else fs.linesets.new("contour")
    ls.select_by_visibility = True
    ls.visibility = "VISIBLE"
    ls.select_by_edge_types = True
    ls.select_silhouette = ls.select_border = ls.select_crease = True
    ls.select_contour = ls.select_external_contour = True
    ls.select_by_collection = True
    ls.collection = solids
    if ls.linestyle is None:  # the empty factory scene has no default line style
        ls.linestyle = bpy.data.linestyles.new("contour")
    ls.linestyle.color = (0.0, 0.0, 0.0)
    ls.linestyle.thickness = 1.0
    ls.linestyle.caps = "ROUND"

    return Stage(sc, solids, cam, sun, exr_pass_output(sc, PASSES), mat)


def exr_pass_output(sc, passes) -> bpy.types.Node:
    """A compositor that writes each named render pass to a 32-bit EXR (File Output node).

    Set the returned node's ``base_path`` before each render.
    """
    sc.use_nodes = True
    nt = sc.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    rl = nt.nodes.new("CompositorNodeRLayers")
    comp = nt.nodes.new("CompositorNodeComposite")
    nt.links.new(rl.outputs["Image"], comp.inputs[0])
    fo = nt.nodes.new("CompositorNodeOutputFile")
    fo.format.file_format = "OPEN_EXR"
    fo.format.color_depth = "32"
    fo.format.exr_codec = "NONE"  # uncompressed scanlines: training.hatch_data.exr reads them
    fo.file_slots.clear()
    for name in passes:
        fo.file_slots.new(name)
        nt.links.new(rl.outputs[name], fo.inputs[name])
    return fo


def place_camera(stage: Stage, location, target, lens_mm: float, sensor_mm: float) -> None:
    cam = stage.camera
    cam.location = Vector(location)
    direction = Vector(target) - Vector(location)
    cam.rotation_euler = direction.to_track_quat("-Z", "Y").to_euler()
    cam.data.lens = lens_mm
    cam.data.sensor_width = sensor_mm
    cam.data.sensor_fit = "HORIZONTAL"
    cam.data.clip_start = 0.5
    cam.data.clip_end = 60.0


def place_sun(stage: Stage, light_world) -> None:
    # A sun shines along its local -Z: point +Z at the light.
    stage.sun.rotation_euler = Vector(light_world).to_track_quat("Z", "Y").to_euler()


def render_passes(stage: Stage, out_dir: str) -> dict[str, str]:
    """Render once; the File Output node writes one EXR per pass into out_dir."""
    os.makedirs(out_dir, exist_ok=True)
    stage.output.base_path = out_dir.rstrip("/") + "/"
    bpy.ops.render.render(write_still=False)
    frame = f"{stage.scene.frame_current:04d}"
    return {name: os.path.join(out_dir, f"{name}{frame}.exr") for name in PASSES}


def clear_solids(stage: Stage) -> None:
    for ob in list(stage.solids.objects):
        _remove_object(ob)
