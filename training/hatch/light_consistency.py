"""The light-consistency score: does the hatching follow the light? (DHI issue 7)

No TAM ground truth is needed. A probe set holds the contours of a cube, a cylinder and a
sphere, rendered by the SHAD3S Blender pipeline with a fixed camera under 8 light azimuths
(elevation 40°), together with their diffuse render (N·L), object masks and ground-shadow
masks (`training/hatch/probe/`, made once by `python -m training.hatch.light_consistency
--make-probe`). For each case the model hatches the contour, and we measure

- **shading correlation**: Pearson r, inside the object (lines excluded), between the
  output's local ink density (normalised Gaussian, sigma 4 px at 128²) and 1 - N·L;
  the TAM ground truth itself scores 0.72 (its six tones are a coarse quantisation);
- **shadow direction error**: the angle between (ink-weighted centroid of the output's ink
  on the ground) - (object centroid) and (centroid of the true cast shadow) - (object
  centroid). Cases whose true shadow is hidden behind the object (< 30 visible pixels)
  are left out and counted.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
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
    from training.hatch_data.postprocess import Passes, sample_images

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


def score_case(folder: Path, sketch: np.ndarray) -> dict[str, Any]:
    """Correlation and shadow-direction error of one hatched probe case (sketch: uint8)."""
    cnt_ink = 1.0 - read(folder, "cnt").astype(np.float32) / 255.0
    obj = np.zeros(cnt_ink.shape, bool)
    for m in ("hi", "mid", "sha"):
        obj |= read(folder, m) < 128
    lines = cv2.dilate((cnt_ink > 0.25).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    inside = (cv2.erode(obj.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0) & ~lines
    ink = 1.0 - sketch.astype(np.float32) / 255.0
    # normalised convolution: the local ink density of the object's interior alone, so the
    # contour lines and the ground's shadow around it do not leak in
    w = inside.astype(np.float32)
    density = cv2.GaussianBlur(ink * w, (0, 0), DENSITY_SIGMA) / np.maximum(
        cv2.GaussianBlur(w, (0, 0), DENSITY_SIGMA), 1e-6
    )
    n_dot_l = (read(folder, "dif").astype(np.float32) / 255.0 - AMBIENT) / (1.0 - AMBIENT)
    target = 1.0 - np.clip(n_dot_l, 0.0, 1.0)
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
    return {"correlation": corr, "shadow_error_deg": err}


def hatch_probe(
    model: HatchModel, folder: Path, seed: int = 0, texture: str = TEXTURE
) -> np.ndarray:
    """The model's sketch of one probe case, straight in the training framing (uint8)."""
    from daemon.hatch.tam import load_texture_set

    cnt = read(folder, "cnt")
    ill = read(folder, "ill")
    tex = scale_texture(load_texture_set(texture), model.size / TAM_REFERENCE_SIZE)
    if cnt.shape[0] != model.size:
        cnt = cv2.resize(cnt, (model.size, model.size), interpolation=cv2.INTER_AREA)
        ill = cv2.resize(ill, (model.size, model.size), interpolation=cv2.INTER_AREA)
    window = texture_window(tex, *cnt.shape, np.random.default_rng(seed))
    out = model.run(to_unit(cnt)[None, None], to_unit(ill)[None, None], to_unit(window)[None], None)
    sketch = from_unit(out["sketch"][0, 0])
    size = read(folder, "cnt").shape[0]
    if sketch.shape[0] != size:
        sketch = cv2.resize(sketch, (size, size), interpolation=cv2.INTER_AREA)
    return sketch


def light_consistency(
    model: HatchModel, probe: Path = PROBE_DIR, texture: str = TEXTURE
) -> tuple[dict, np.ndarray]:
    """Scores over every probe case, and a contact sheet (rows: shapes, columns: azimuths)."""
    from daemon.hatch.demo import light_badge

    cases: dict[str, dict[str, Any]] = {}
    rows = []
    for shape in SHAPES:
        cells = []
        for az in AZIMUTHS:
            folder = probe / case_id(shape, az)
            sketch = hatch_probe(model, folder, texture=texture)
            cases[case_id(shape, az)] = score_case(folder, sketch)
            cells.append(light_badge(np.repeat(sketch[:, :, None], 3, axis=2), az, ELEVATION))
        rows.append(np.concatenate(cells, axis=1))
    sheet = np.concatenate(rows, axis=0)
    corrs = [c["correlation"] for c in cases.values() if c["correlation"] is not None]
    errs = [c["shadow_error_deg"] for c in cases.values() if c["shadow_error_deg"] is not None]
    summary = {
        "mean_correlation": round(float(np.mean(corrs)), 3) if corrs else None,
        "mean_shadow_error_deg": round(float(np.mean(errs)), 1) if errs else None,
        "median_shadow_error_deg": round(float(np.median(errs)), 1) if errs else None,
        "cases": len(cases),
        "cases_with_visible_shadow": len(errs),
        "per_shape_correlation": {
            s: round(
                float(
                    np.mean(
                        [
                            cases[case_id(s, a)]["correlation"]
                            for a in AZIMUTHS
                            if cases[case_id(s, a)]["correlation"] is not None
                        ]
                        or [np.nan]
                    )
                ),
                3,
            )
            for s in SHAPES
        },
        "elevation": ELEVATION,
        "texture": texture,
        "per_case": {
            k: {kk: (round(v, 3) if isinstance(v, float) else v) for kk, v in c.items()}
            for k, c in cases.items()
        },
    }
    return summary, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)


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
