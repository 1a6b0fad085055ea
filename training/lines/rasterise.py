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


def _fixed_point(stroke: np.ndarray, width: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A stroke's points in supersampled fixed point, and its widths in supersampled px."""
    ss = SUPERSAMPLE
    pts = np.round(((stroke + 0.5) * ss - 0.5) * (1 << _SHIFT)).astype(np.int32)
    return pts, np.maximum(1, np.round(width * ss)).astype(np.int32)


def _draw(layer: np.ndarray, pts: np.ndarray, thick: np.ndarray) -> None:
    """One stroke in white on a uint8 layer: a dot, or round-capped thick segments."""
    if len(pts) == 1:
        cv2.circle(layer, tuple(pts[0]), int(thick[0]) << (_SHIFT - 1), 255, -1, cv2.LINE_8, _SHIFT)
    for i in range(len(pts) - 1):
        t = int((thick[i] + thick[i + 1] + 1) // 2)
        cv2.line(layer, tuple(pts[i]), tuple(pts[i + 1]), 255, t, cv2.LINE_8, _SHIFT)


def coverage(
    strokes: list[np.ndarray],
    size: int,
    widths: list[np.ndarray],
    darkness: list[float] | None = None,
) -> np.ndarray:
    """Ink coverage in [0, 1] (float32, size×size); per-stroke darkness scales a stroke's ink."""
    ss = SUPERSAMPLE
    side = size * ss
    big = np.zeros((side, side), dtype=np.float32)
    for k, (stroke, width) in enumerate(zip(strokes, widths, strict=True)):
        pts, thick = _fixed_point(stroke, width)
        # Draw each stroke on a canvas of its own bounding box (grown by its half width), not
        # on the whole supersampled page: an integer-pixel shift rasterises the same pixels,
        # and the per-stroke clear, convert and maximum then touch only the stroke's box.
        pad = int(thick.max()) // 2 + 2
        lo = (pts.min(axis=0) >> _SHIFT) - pad
        hi = (pts.max(axis=0) >> _SHIFT) + pad + 1
        x0, y0 = max(0, int(lo[0])), max(0, int(lo[1]))
        x1, y1 = min(side, int(hi[0])), min(side, int(hi[1]))
        if x0 >= x1 or y0 >= y1:
            continue  # wholly off the page
        layer = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
        pts = pts - (np.array([x0, y0], np.int32) << _SHIFT)
        _draw(layer, pts, thick)
        dark = 1.0 if darkness is None else darkness[k]
        # Overlapping strokes do not get darker than the darkest one (one pen, one ink).
        box = big[y0:y1, x0:x1]
        np.maximum(box, layer.astype(np.float32) * (dark / 255.0), out=box)
    return cv2.resize(big, (size, size), interpolation=cv2.INTER_AREA)


def full_page_coverage(
    strokes: list[np.ndarray], size: int, widths: list[np.ndarray]
) -> np.ndarray:
    """``coverage`` as it was before each stroke got a box of its own: every stroke drawn on
    the whole supersampled page. Kept as the reference that the tests hold ``coverage`` to,
    pixel for pixel, and the baseline of benchmarks/bench_lines_data.py."""
    ss = SUPERSAMPLE
    big = np.zeros((size * ss, size * ss), dtype=np.float32)
    layer = np.zeros((size * ss, size * ss), dtype=np.uint8)
    for stroke, width in zip(strokes, widths, strict=True):
        layer[:] = 0
        pts, thick = _fixed_point(stroke, width)
        _draw(layer, pts, thick)
        np.maximum(big, layer.astype(np.float32) * (1.0 / 255.0), out=big)
    return cv2.resize(big, (size, size), interpolation=cv2.INTER_AREA)
