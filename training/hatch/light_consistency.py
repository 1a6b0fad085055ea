"""The light-consistency score: does the hatching follow the light? (DHI issue 7)

No TAM ground truth is needed. A probe set holds the contours of a cube, a cylinder and a
sphere, rendered by the SHAD3S Blender pipeline with a fixed camera under 8 light azimuths
(elevation 40°), together with their diffuse render (N·L), object masks, ground-shadow
masks, and the pipeline's own TAM target and six-tone map (`training/hatch/probe/`, made
once by `python -m training.hatch.light_consistency --make-probe`). For each case the model
hatches the contour, and we measure

- **shading correlation**: Pearson r, inside the object (lines excluded), between the
  output's local ink density (normalised Gaussian, sigma 4 px at 128²) and 1 - N·L;
- **shadow direction error**: the angle between (ink-weighted centroid of the output's ink
  on the ground) - (object centroid) and (centroid of the true cast shadow) - (object
  centroid). Cases whose true shadow is hidden behind the object (< 30 visible pixels)
  are left out and counted.

Every case is drawn with 8 fixed texture origins and its scores averaged: with a single
origin, where the strokes happen to fall moves every case's correlation alike (a light-blind
uniform hatching scored -0.26..0.22). Cases whose ground truth draws the object in one tone
(`is_flat`: the cube lit from behind the viewer) have no shading to follow; they are left out
of the correlation and counted. The same score is given, beside the model's, for the
pipeline's own TAM targets (the ceiling: 0.66 mean, cube 0.73, cylinder 0.68, sphere 0.58)
and for two non-learned hatchers (`uniform`, ~0; `inflation`, silhouette-inflation shading
from the contour and the light, 0.48).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from daemon.hatch.gnomon import AMBIENT
from daemon.hatch.infer import (
    TAM_REFERENCE_SIZE,
    HatchModel,
    from_unit,
    scale_texture,
    texture_window,
    to_unit,
)

PROBE_DIR = Path(__file__).parent / "probe"
SHAPES = ("cube", "cylinder", "sphere")
AZIMUTHS = tuple(range(0, 360, 45))
ELEVATION = 40.0
CAMERA_POLAR_DEG = 51.0  # the middle of the synthesis's camera range (30..72 from the zenith)
CAMERA_DISTANCE = 5.4
TEXTURE = "diagonal"
DENSITY_SIGMA = 4.0  # px at 128²: about two hatch spacings
MIN_SHADOW_PIXELS = 30
N_ORIGINS = 8  # texture origins each case is drawn and scored with (see texture_origins)
ORIGIN_SEED = 7
FLAT_TONE_FRACTION = 0.95  # ground truth this uniform inside the object: no shading to follow
TONES_FILE = "tones"  # tone index 0..5 stored as index * TONE_STEP, so the PNG is viewable
TONE_STEP = 51


def case_id(shape: str, az: int) -> str:
    return f"{shape}_az{az:03d}"


# ---- making the probe (needs Blender; run once, the result is committed) -------------------


def make_probe(
    out: Path = PROBE_DIR, size: int = 128, samples: int = 4, azimuths: tuple[int, ...] = AZIMUTHS
) -> list[Path]:
    from daemon.hatch.light import light_vector_world
    from daemon.hatch.tam import load_texture_set
    from daemon.imageio import save_png
    from training.hatch_data.blender import find_blender
    from training.hatch_data.exr import read_exr
    from training.hatch_data.postprocess import (
        Breakpoints,
        Passes,
        masks,
        sample_images,
        tone_map,
    )

    blender = find_blender()
    right = (1.0, 0.0, 0.0)  # camera on -Y looking along +Y: world = camera-relative frame
    t = math.radians(CAMERA_POLAR_DEG)
    offset = (0.0, -CAMERA_DISTANCE * math.sin(t), CAMERA_DISTANCE * math.cos(t))
    work = Path(tempfile.mkdtemp(prefix="dhi-probe-"))
    lights = {az: light_vector_world(az, ELEVATION, right) for az in azimuths}
    job = {
        "size": size,
        "samples": samples,
        "line_px": max(1.0, 1.5 * size / 256),
        "camera": {"offset": offset, "lens_mm": 50.0, "sensor_mm": 36.0},
        "shapes": [
            {
                "kind": shape,
                "scale": [1.0, 1.0, 1.0],
                "cases": [
                    {
                        "id": case_id(shape, az),
                        "light_world": lights[az],
                        "dir": str(work / f"{shape}{az}"),
                    }
                    for az in azimuths
                ],
            }
            for shape in SHAPES
        ],
    }
    job_path = work / "job.json"
    job_path.write_text(json.dumps(job))
    script = Path(__file__).with_name("probe_blender.py")
    cmd = [
        blender.path,
        "-b",
        "--factory-startup",
        "-noaudio",
        "-P",
        str(script),
        "--",
        str(job_path),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    events = [json.loads(x[6:]) for x in proc.stdout.splitlines() if x.startswith("PROBE ")]
    errors = [e for e in events if e["event"] == "error"]
    if errors or proc.returncode != 0:
        raise RuntimeError(f"Blender probe render failed: {errors or proc.stderr[-2000:]}")
    tex = scale_texture(load_texture_set(TEXTURE), size / TAM_REFERENCE_SIZE)
    written = []
    for ev in (e for e in events if e["event"] == "render"):
        shape, az = ev["id"].rsplit("_az", 1)
        files = ev["files"]
        passes = Passes(
            diffuse=read_exr(files["DiffDir"])["R"],
            index=read_exr(files["IndexOB"])["R"],
            lines=read_exr(files["Freestyle"])["A"],
        )
        light = lights[int(az)]
        images = sample_images(passes, float(az), ELEVATION, light[2], tex, (0, 0))
        folder = out / ev["id"]
        folder.mkdir(parents=True, exist_ok=True)
        for name, img in images.items():
            save_png(folder / f"{name}.png", img[:, :, None])
        # the six-tone index map, so the ground truth can be re-textured with any set
        tones = tone_map(masks(passes, light[2], Breakpoints()), "white", True)
        save_png(folder / f"{TONES_FILE}.png", (tones * TONE_STEP).astype(np.uint8)[:, :, None])
        meta = {"shape": shape, "azimuth": int(az), "elevation": ELEVATION, "light_world": light}
        (folder / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
        written.append(folder)
    return written


# ---- scoring ------------------------------------------------------------------------------


def read(folder: Path, name: str) -> np.ndarray:
    img = cv2.imread(str(folder / f"{name}.png"), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FileNotFoundError(f"{folder / name}.png is missing; make the probe first")
    return img


def centroid(weights: np.ndarray) -> np.ndarray | None:
    total = float(weights.sum())
    if total <= 1e-6:
        return None
    ys, xs = np.mgrid[: weights.shape[0], : weights.shape[1]]
    return np.array([(xs * weights).sum() / total, (ys * weights).sum() / total])


def case_masks(folder: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(object, contour lines, interior scored for shading) of one probe case, all bool."""
    cnt_ink = 1.0 - read(folder, "cnt").astype(np.float32) / 255.0
    obj = np.zeros(cnt_ink.shape, bool)
    for m in ("hi", "mid", "sha"):
        obj |= read(folder, m) < 128
    lines = cv2.dilate((cnt_ink > 0.25).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    inside = (cv2.erode(obj.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0) & ~lines
    return obj, lines, inside


def shading_target(folder: Path) -> np.ndarray:
    """1 - N·L from the probe's diffuse render (dif = tone(N·L·visibility), light.py's L)."""
    n_dot_l = (read(folder, "dif").astype(np.float32) / 255.0 - AMBIENT) / (1.0 - AMBIENT)
    return 1.0 - np.clip(n_dot_l, 0.0, 1.0)


def read_tones(folder: Path) -> np.ndarray | None:
    """The case's six-tone index map (0 paper .. 5 ink), or None for a probe made without it."""
    path = folder / f"{TONES_FILE}.png"
    if not path.exists():
        return None
    return (read(folder, TONES_FILE).astype(np.int32) + TONE_STEP // 2) // TONE_STEP


def is_flat(folder: Path, inside: np.ndarray) -> bool:
    """True when the ground truth draws the scored interior in (almost) one tone: the light
    leaves nothing for hatching to show there (the cube lit from behind the viewer has front
    N·L 0.77 and top 0.64, both highlight), so a correlation would only measure texture noise."""
    tones = read_tones(folder)
    if tones is None or not inside.any():
        return False
    counts = np.bincount(tones[inside].ravel(), minlength=6)
    return counts.max() >= FLAT_TONE_FRACTION * counts.sum()


def score_case(folder: Path, sketch: np.ndarray) -> dict[str, Any]:
    """Correlation and shadow-direction error of one hatched probe case (sketch: uint8).

    `flat` marks a case whose ground truth shows no shading (`is_flat`): its correlation is
    reported but left out of the means, as a hidden shadow is left out of the shadow error."""
    obj, lines, inside = case_masks(folder)
    ink = 1.0 - sketch.astype(np.float32) / 255.0
    # normalised convolution: the local ink density of the object's interior alone, so the
    # contour lines and the ground's shadow around it do not leak in
    w = inside.astype(np.float32)
    density = cv2.GaussianBlur(ink * w, (0, 0), DENSITY_SIGMA) / np.maximum(
        cv2.GaussianBlur(w, (0, 0), DENSITY_SIGMA), 1e-6
    )
    target = shading_target(folder)
    a, b = density[inside], target[inside]
    corr = None
    if a.size > 20 and a.std() > 1e-6 and b.std() > 1e-6:
        corr = float(np.corrcoef(a, b)[0, 1])
    # cast shadow: predicted ink on the ground, away from the object and its lines
    near = cv2.dilate(obj.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    ground = ~near & ~lines
    true_shw = (read(folder, "shw") < 128) & ~obj
    c_obj = centroid(obj.astype(np.float32))
    c_true = centroid(true_shw.astype(np.float32))
    c_pred = centroid(np.where(ground, ink, 0.0) ** 2)  # squared: dark shadow over faint noise
    err = None
    visible = true_shw.sum() >= MIN_SHADOW_PIXELS
    if c_obj is not None and c_true is not None and c_pred is not None and visible:
        v_true, v_pred = c_true - c_obj, c_pred - c_obj
        cos = float(v_true @ v_pred / (np.linalg.norm(v_true) * np.linalg.norm(v_pred) + 1e-9))
        err = math.degrees(math.acos(max(-1.0, min(1.0, cos))))
    return {"correlation": corr, "shadow_error_deg": err, "flat": is_flat(folder, inside)}


# ---- references: what the score gives for the ground truth and for non-learned hatchers ---


@functools.lru_cache(maxsize=16)
def probe_textures(texture: str, size: int) -> np.ndarray:
    from daemon.hatch.tam import load_texture_set

    return scale_texture(load_texture_set(texture), size / TAM_REFERENCE_SIZE)


def texture_origins(texture: str, size: int, n: int = N_ORIGINS) -> list[tuple[int, int]]:
    """The (row, col) texture origins every hatcher is scored with (fixed, seeded).

    One origin is not enough: where a texture's strokes happen to fall shifts the interior's
    ink density, and one shared origin shifts every case alike; a light-blind uniform
    hatching then scores anywhere in -0.26..0.22 (mean 0.02, sd 0.16 over 12 origins)."""
    tex = probe_textures(texture, size)
    rng = np.random.default_rng(ORIGIN_SEED)
    return [(int(rng.integers(tex.shape[1])), int(rng.integers(tex.shape[2]))) for _ in range(n)]


def render_tones(
    folder: Path, tones: np.ndarray, texture: str, origin: tuple[int, int] = (0, 0)
) -> np.ndarray:
    """A tone map drawn like the data pipeline's `sk`: TAM strokes, the contour in ink."""
    from daemon.hatch.tam import tam_render

    line = read(folder, "cnt").astype(np.float32) / 255.0  # 1 - Freestyle coverage
    hatch = tam_render(tones.astype(np.uint8), probe_textures(texture, line.shape[0]), origin)
    return np.clip(hatch.astype(np.float32) * line + 0.5, 0, 255).astype(np.uint8)


def ground_truth_sketch(
    folder: Path, texture: str = TEXTURE, origin: tuple[int, int] = (0, 0)
) -> np.ndarray:
    """The TAM target the SHAD3S pipeline makes for this case (its `sk`), with any texture
    and texture origin (the stored `sk` is the default texture at origin (0, 0))."""
    tones = read_tones(folder)
    if tones is None:
        if texture != TEXTURE or tuple(origin) != (0, 0):
            raise FileNotFoundError(f"{folder} has no {TONES_FILE}.png: remake the probe")
        return read(folder, "sk")
    return render_tones(folder, tones, texture, origin)


def silhouette(folder: Path) -> np.ndarray:
    """The object's region as the contour alone gives it: the convex hull of its lines (the
    probe's three solids project to convex outlines; a flood fill leaks through line gaps)."""
    cnt = read(folder, "cnt")
    ys, xs = np.nonzero(cnt < 160)
    region = np.zeros(cnt.shape, np.uint8)
    if len(xs) >= 3:
        hull = cv2.convexHull(np.stack([xs, ys], axis=1).astype(np.int32))
        cv2.fillConvexPoly(region, hull, 1)
    return region > 0


def baseline_sketch(
    folder: Path, kind: str, texture: str = TEXTURE, origin: tuple[int, int] = (0, 0)
) -> np.ndarray:
    """A non-learned hatcher from the contour and the light alone (no shadow is drawn).

    - `uniform`: one mid tone inside the silhouette: blind to the light, the floor (~0).
    - `inflation`: the silhouette inflated into a height field (h = sqrt(d (2R - d)) of the
      distance d to the outline, R its maximum: a disc becomes a hemisphere), its normals
      turned into the world through the probe's fixed camera tilt, N·L with the case's light,
      six-tone cel shading with the data pipeline's breakpoints."""
    from training.hatch_data.postprocess import Breakpoints

    region = silhouette(folder)
    tones = np.zeros(region.shape, np.uint8)
    if kind == "uniform":
        tones[region] = 2
        return render_tones(folder, tones, texture, origin)
    if kind != "inflation":
        raise ValueError(f"unknown baseline {kind!r}: use uniform or inflation")
    d = cv2.distanceTransform(region.astype(np.uint8), cv2.DIST_L2, 5).astype(np.float64)
    r = max(float(d.max()), 1.0)
    h = np.sqrt(np.clip(d * (2 * r - d), 0, None))
    gy, gx = np.gradient(cv2.GaussianBlur(h, (0, 0), 1.0))
    # camera frame: x right, y up (image rows grow downwards), z towards the viewer
    n_cam = np.stack([-gx, gy, np.ones_like(h)], axis=-1)
    n_cam /= np.linalg.norm(n_cam, axis=-1, keepdims=True)
    t = math.radians(CAMERA_POLAR_DEG)
    frame = ((1.0, 0.0, 0.0), (0.0, math.cos(t), math.sin(t)), (0.0, -math.sin(t), math.cos(t)))
    light = json.loads((folder / "meta.json").read_text())["light_world"]
    p = np.clip(n_cam @ np.array([np.dot(light, v) for v in frame]), 0.0, 1.0)
    bp = Breakpoints()
    tones[region] = 3
    tones[region & (p >= bp.midtone)] = 2
    tones[region & (p >= bp.highlight)] = 1
    tones[region & (p >= bp.white)] = 0
    return render_tones(folder, tones, texture, origin)


REFERENCES = ("ground_truth", "uniform", "inflation")
# (case folder, texture origins) -> one sketch per origin
Draw = Callable[[Path, list[tuple[int, int]]], list[np.ndarray]]


def reference_draw(kind: str, texture: str = TEXTURE) -> Draw:
    if kind == "ground_truth":
        return lambda folder, origins: [ground_truth_sketch(folder, texture, o) for o in origins]
    return lambda folder, origins: [baseline_sketch(folder, kind, texture, o) for o in origins]


def score_probe(
    draw: Draw, probe: Path = PROBE_DIR, texture: str = TEXTURE, n_origins: int = N_ORIGINS
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Every probe case drawn at each texture origin and scored; per case the means over the
    origins. Returns (summary, {case: the first origin's sketch})."""
    size = read(probe / case_id(SHAPES[0], AZIMUTHS[0]), "cnt").shape[0]
    origins = texture_origins(texture, size, n_origins)
    cases: dict[str, dict[str, Any]] = {}
    runs: list[dict[str, dict[str, Any]]] = [{} for _ in origins]
    first = {}
    for s in SHAPES:
        for a in AZIMUTHS:
            k, folder = case_id(s, a), probe / case_id(s, a)
            sketches = draw(folder, origins)
            for j, sketch in enumerate(sketches):
                runs[j][k] = score_case(folder, sketch)
            first[k] = sketches[0]
            scores = [r[k] for r in runs]
            corr = [c["correlation"] for c in scores if c["correlation"] is not None]
            err = [c["shadow_error_deg"] for c in scores if c["shadow_error_deg"] is not None]
            cases[k] = {
                "correlation": float(np.mean(corr)) if corr else None,
                "shadow_error_deg": float(np.mean(err)) if err else None,
                "flat": scores[0]["flat"],
            }
    summary = summarise(cases)
    per_origin = [summarise(r)["mean_correlation"] for r in runs]
    per_origin = [v for v in per_origin if v is not None]
    summary["texture_origins"] = len(origins)
    summary["correlation_sd_over_origins"] = (
        round(float(np.std(per_origin)), 3) if len(per_origin) > 1 else None
    )
    summary["per_case"] = {
        k: {
            "correlation": _round(c["correlation"]),
            "shadow_error_deg": _round(c["shadow_error_deg"]),
            **({"flat": True} if c["flat"] else {}),
        }
        for k, c in cases.items()
    }
    return summary, first


def summarise(cases: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Means over the scored cases (flat cases and hidden shadows left out, and counted)."""
    scored = {k: c for k, c in cases.items() if c["correlation"] is not None and not c["flat"]}
    corrs = [c["correlation"] for c in scored.values()]
    errs = [c["shadow_error_deg"] for c in cases.values() if c["shadow_error_deg"] is not None]

    def mean(v: list[float]) -> float | None:
        return round(float(np.mean(v)), 3) if v else None

    return {
        "mean_correlation": mean(corrs),
        "mean_shadow_error_deg": round(float(np.mean(errs)), 1) if errs else None,
        "median_shadow_error_deg": round(float(np.median(errs)), 1) if errs else None,
        "cases": len(cases),
        "cases_scored_for_shading": len(scored),
        "cases_flat": sorted(k for k, c in cases.items() if c["flat"]),
        "cases_with_visible_shadow": len(errs),
        "per_shape_correlation": {
            s: mean([c["correlation"] for k, c in scored.items() if k.startswith(s + "_")])
            for s in SHAPES
        },
    }


@functools.lru_cache(maxsize=16)
def reference_scores(
    probe: Path = PROBE_DIR,
    texture: str = TEXTURE,
    kinds: tuple[str, ...] = REFERENCES,
    n_origins: int = N_ORIGINS,
) -> dict[str, dict[str, Any]]:
    """The score of the ground truth (the ceiling a model can be held to) and of the baselines
    (cached: the same for every model; treat the result as read-only)."""
    return {k: score_probe(reference_draw(k, texture), probe, texture, n_origins)[0] for k in kinds}


def probe_inputs(folder: Path, side: int) -> tuple[int, np.ndarray, np.ndarray]:
    """(the probe's own side, contour, hint) of one case, at a model's working side."""
    cnt, ill = read(folder, "cnt"), read(folder, "ill")
    size = cnt.shape[0]
    if size != side:
        cnt = cv2.resize(cnt, (side, side), interpolation=cv2.INTER_AREA)
        ill = cv2.resize(ill, (side, side), interpolation=cv2.INTER_AREA)
    return size, cnt, ill


def hatch_probe(
    model: HatchModel,
    folder: Path,
    seed: int = 0,
    texture: str = TEXTURE,
    origins: list[tuple[int, int]] | None = None,
) -> list[np.ndarray]:
    """The model's sketches of one probe case, straight in the training framing (uint8), one
    per texture origin (row, col, in the model's pixels), in one batch; without origins, one
    sketch from a random origin drawn from `seed`."""
    size, cnt, ill = probe_inputs(folder, model.size)
    tex = probe_textures(texture, model.size)
    rng = np.random.default_rng(seed)
    windows = np.stack([texture_window(tex, *cnt.shape, rng, o) for o in (origins or [None])])
    n = len(windows)
    c = np.repeat(to_unit(cnt)[None, None], n, axis=0)
    i = np.repeat(to_unit(ill)[None, None], n, axis=0)
    out = model.run(c, i, to_unit(windows), None)["sketch"][:, 0]
    sketches = [from_unit(o) for o in out]
    if model.size != size:
        sketches = [cv2.resize(x, (size, size), interpolation=cv2.INTER_AREA) for x in sketches]
    return sketches


# The masks' tones (highlight, midtone, shade, cast shadow) in ink, light to dark.
MASK_TONES = (1 / 3, 1 / 2, 2 / 3, 1.0)


def mask_tone_sketch(masks: np.ndarray) -> np.ndarray:
    """(4, H, W) mask probabilities (1 = in the mask, in MASKS' order) as a flat grey
    "sketch" whose ink is each pixel's expected tone under them (soft, as G2 reads them);
    a pixel in no mask is paper."""
    p = np.clip(masks.astype(np.float32), 0.0, 1.0)
    tones = np.asarray(MASK_TONES, np.float32)[:, None, None]
    total = p.sum(axis=0)
    ink = (tones * p).sum(axis=0) / np.maximum(total, 1e-6) * np.minimum(total, 1.0)
    return np.clip(255.0 * (1.0 - ink) + 0.5, 0, 255).astype(np.uint8)


@functools.lru_cache(maxsize=4)
def ground_truth_mask_scores(probe: Path = PROBE_DIR) -> dict[str, float | None]:
    """Per case, the shading correlation of the true masks (None where the case is flat or
    has nothing to correlate); the same for every model, so computed once."""
    from daemon.models.hatch_nets import MASKS

    scores: dict[str, float | None] = {}
    for s in SHAPES:
        for a in AZIMUTHS:
            folder = probe / case_id(s, a)
            true = np.stack([(read(folder, m) < 128).astype(np.float32) for m in MASKS])
            ref = score_case(folder, mask_tone_sketch(true))
            scores[case_id(s, a)] = None if ref["flat"] else ref["correlation"]
    return scores


def mask_correlation(model: HatchModel, probe: Path = PROBE_DIR) -> dict[str, Any] | None:
    """The shading correlation of a split model's masks (G1 alone), with the ground truth
    masks' beside it: tells whether the light is lost in G1 (the masks) or in G2 (drawing
    them). None for a model without masks."""
    if not model.has_masks:
        return None
    got: dict[str, list[float]] = {s: [] for s in SHAPES}
    truth: dict[str, list[float]] = {s: [] for s in SHAPES}
    reference = ground_truth_mask_scores(probe)
    for s in SHAPES:
        for a in AZIMUTHS:
            ref = reference[case_id(s, a)]
            if ref is None:  # flat, or nothing to correlate: left out, as in the sketch score
                continue
            folder = probe / case_id(s, a)
            size, cnt, ill = probe_inputs(folder, model.size)
            # G1 sees only the contour and the hint: any texture window will do
            tex = probe_textures(TEXTURE, model.size)
            window = texture_window(tex, *cnt.shape, np.random.default_rng(0), (0, 0))
            c, i = to_unit(cnt)[None, None], to_unit(ill)[None, None]
            out = model.run(c, i, to_unit(window)[None], None)
            masks = (1.0 - out["masks"][0]) / 2.0  # the mask PNGs are black on white
            masks = np.stack([cv2.resize(m, (size, size)) for m in masks])
            ours = score_case(folder, mask_tone_sketch(masks))["correlation"]
            # masks that put the whole interior in one tone follow no light: 0, not left out
            got[s].append(ours if ours is not None else 0.0)
            truth[s].append(ref)

    def means(v: dict[str, list[float]]) -> dict[str, float | None]:
        per = {k: round(float(np.mean(x)), 3) if x else None for k, x in v.items()}
        flat = [c for x in v.values() for c in x]
        return {**per, "mean": round(float(np.mean(flat)), 3) if flat else None}

    return {"model": means(got), "ground_truth": means(truth)}


def light_consistency(
    model: HatchModel,
    probe: Path = PROBE_DIR,
    texture: str = TEXTURE,
    n_origins: int = N_ORIGINS,
) -> tuple[dict, np.ndarray]:
    """Scores over every probe case, with the ground truth's and the baselines' scores beside
    them, and a contact sheet (rows: shapes, columns: azimuths; the light drawn on each)."""
    from daemon.hatch.demo import light_badge

    def draw(folder: Path, origins: list[tuple[int, int]]) -> list[np.ndarray]:
        # the model draws at its own size: scale the origins as the texture is scaled
        k = model.size / read(folder, "cnt").shape[0]
        scaled = [(round(o[0] * k), round(o[1] * k)) for o in origins]
        return hatch_probe(model, folder, texture=texture, origins=scaled)

    summary, sketches = score_probe(draw, probe, texture, n_origins)
    rows = [
        np.concatenate(
            [
                light_badge(np.repeat(sketches[case_id(s, a)][:, :, None], 3, axis=2), a, ELEVATION)
                for a in AZIMUTHS
            ],
            axis=1,
        )
        for s in SHAPES
    ]
    refs = reference_scores(probe, texture, n_origins=n_origins)
    gt = refs["ground_truth"]
    summary |= {
        "elevation": ELEVATION,
        "texture": texture,
        # the same score for the pipeline's own TAM targets (the ceiling) and for baselines
        "ground_truth_correlation": {**gt["per_shape_correlation"], "mean": gt["mean_correlation"]},
        "ground_truth_shadow_error_deg": gt["mean_shadow_error_deg"],
        "baseline_correlation": {k: refs[k]["mean_correlation"] for k in REFERENCES[1:]},
    }
    for k, c in summary["per_case"].items():
        c["ground_truth_correlation"] = gt["per_case"][k]["correlation"]
    masks = mask_correlation(model, probe)
    if masks is not None:
        summary["mask_correlation"] = masks
    sheet = np.concatenate(rows, axis=0)
    return summary, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)


def _round(v: float | None) -> float | None:
    return round(v, 3) if isinstance(v, float) else v


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="make the light-consistency probe set (Blender)")
    p.add_argument("--make-probe", action="store_true")
    p.add_argument("--out", type=Path, default=PROBE_DIR)
    args = p.parse_args(argv)
    if args.make_probe:
        for f in make_probe(args.out):
            print(f"wrote {f}")
        return 0
    p.print_help()
    return 2


if __name__ == "__main__":
    sys.exit(main())
