"""`make demo` step: hatch the bundled contour drawings under three lights, as a contact sheet.

Reads `samples/contours/*.png` (held-out SHAD3S contours and a cube, a cylinder and a
sphere), hatches each through the `hatch` op with three light directions, and writes one
composite per (drawing, light) plus `hatch_contact_sheet.png`, each cell stamped with a
badge that shows the light: the arrow points where the light comes from, seen from above
(right = 0°, up = 90° = from behind the object), shortened as the light rises.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from daemon.demo import SAMPLES

LIGHTS = ((30.0, 35.0), (150.0, 45.0), (270.0, 60.0))  # (azimuth, elevation) in degrees
CELL = 256


def light_badge(rgb: np.ndarray, azimuth: float, elevation: float) -> np.ndarray:
    """A copy of an RGB uint8 image with the light direction drawn in its top-left corner."""
    img = np.ascontiguousarray(rgb.copy())
    h = img.shape[0]
    r = max(10, h // 10)
    c = (r + 4, r + 4)
    cv2.circle(img, c, r, (200, 200, 200), 1, cv2.LINE_AA)
    length = r * math.cos(math.radians(elevation))
    a = math.radians(azimuth)
    tip = (int(round(c[0] + length * math.cos(a))), int(round(c[1] - length * math.sin(a))))
    cv2.arrowedLine(img, c, tip, (230, 120, 0), max(1, h // 128), cv2.LINE_AA, tipLength=0.35)
    cv2.circle(img, c, max(2, r // 5), (230, 120, 0), -1, cv2.LINE_AA)  # the light's own marker
    if h >= 160:
        cv2.putText(
            img,
            f"az {azimuth:.0f} el {elevation:.0f}",
            (4, h - 6),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (230, 120, 0),
            1,
            cv2.LINE_AA,
        )
    return img


def fit_cell(grey: np.ndarray, size: int = CELL) -> np.ndarray:
    h, w = grey.shape
    s = size / max(h, w)
    small = cv2.resize(
        grey, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA
    )
    cell = np.full((size, size), 255, np.uint8)
    y, x = (size - small.shape[0]) // 2, (size - small.shape[1]) // 2
    cell[y : y + small.shape[0], x : x + small.shape[1]] = small
    return cell


def demo(out: Path) -> list[Path]:
    import daemon.hatch.ops as hatch_ops
    from daemon.hatch.infer import composite
    from daemon.imageio import load_image, save_png, to_gray_on_white
    from daemon.ops import Job

    drawings = sorted((SAMPLES / "contours").glob("*.png"))
    if not drawings:
        raise FileNotFoundError(f"no sample drawings in {SAMPLES / 'contours'}")
    folder = out / "hatch"
    folder.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    rows = []
    for path in drawings:
        image = load_image(path)
        grey = to_gray_on_white(image)
        cells = [np.repeat(fit_cell(grey)[:, :, None], 3, axis=2)]
        for az, el in LIGHTS:
            job = Job(
                "demo", "hatch", {"azimuth": az, "elevation": el, "seed": 1}, {"image": image}
            )
            layer = dict(hatch_ops.hatch(job).buffers)["layer"]
            comp = composite(grey, layer)
            dst = folder / f"{path.stem}_az{az:03.0f}_el{el:02.0f}.png"
            save_png(dst, comp[:, :, None])
            written.append(dst)
            cells.append(light_badge(np.repeat(fit_cell(comp)[:, :, None], 3, axis=2), az, el))
        rows.append(np.concatenate([np.pad(c, ((2, 2), (2, 2), (0, 0))) for c in cells], axis=1))
    sheet = np.concatenate(rows, axis=0)
    dst = out / "hatch_contact_sheet.png"
    save_png(dst, sheet)
    written.append(dst)
    return written
