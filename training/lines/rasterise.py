"""Anti-aliased rasterising of polylines with a pressure-like width profile.

OpenCV draws the strokes on a 4x supersampled canvas (thick lines get round
ends, so joins and caps look like a pen's), which is then area-averaged down:
that gives true anti-aliasing and quarter-pixel control of the pen width.
The pixel-centre convention maps canvas x to supersampled (x + 0.5) * S - 0.5.
"""

from __future__ import annotations

import cv2
import numpy as np

SUPERSAMPLE = 4
_SHIFT = 4  # OpenCV fixed-point fraction bits for sub-pixel coordinates


def width_profile(
    stroke: np.ndarray, pen_width: float, rng: np.random.Generator | None, amount: float = 0.25
) -> np.ndarray:
    """Per-point pen width: a slow sinusoidal pressure variation along the arc length."""
    if rng is None or amount <= 0:
        return np.full(len(stroke), pen_width, dtype=np.float32)
    seg = np.linalg.norm(np.diff(stroke, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    a = rng.uniform(0.0, amount)
    wavelength = rng.uniform(30.0, 120.0)
    phase = rng.uniform(0, 2 * np.pi)
    return (pen_width * (1.0 + a * np.sin(2 * np.pi * s / wavelength + phase))).astype(np.float32)


def coverage(
    strokes: list[np.ndarray],
    size: int,
    widths: list[np.ndarray],
    darkness: list[float] | None = None,
) -> np.ndarray:
    """Ink coverage in [0, 1] (float32, size×size); per-stroke darkness scales a stroke's ink."""
    ss = SUPERSAMPLE
    big = np.zeros((size * ss, size * ss), dtype=np.float32)
    layer = np.zeros((size * ss, size * ss), dtype=np.uint8)
    for k, (stroke, width) in enumerate(zip(strokes, widths, strict=True)):
        layer[:] = 0
        pts = np.round(((stroke + 0.5) * ss - 0.5) * (1 << _SHIFT)).astype(np.int32)
        thick = np.maximum(1, np.round(width * ss)).astype(np.int32)
        if len(pts) == 1:
            cv2.circle(
                layer, tuple(pts[0]), int(thick[0]) << (_SHIFT - 1), 255, -1, cv2.LINE_8, _SHIFT
            )
        for i in range(len(pts) - 1):
            t = int((thick[i] + thick[i + 1] + 1) // 2)
            cv2.line(layer, tuple(pts[i]), tuple(pts[i + 1]), 255, t, cv2.LINE_8, _SHIFT)
        dark = 1.0 if darkness is None else darkness[k]
        # Overlapping strokes do not get darker than the darkest one (one pen, one ink).
        np.maximum(big, layer.astype(np.float32) * (dark / 255.0), out=big)
    return cv2.resize(big, (size, size), interpolation=cv2.INTER_AREA)
