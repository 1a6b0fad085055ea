"""Normalise, centre and scale a drawing to the canvas (§3.4.1).

Strokes arrive in any source units; the result is in canvas pixels with the
pixel-centre convention (pixel (row i, col j) has its centre at x=j, y=i). The
margin leaves room for the pen's radius and the on-the-fly augmentation.
"""

from __future__ import annotations

import numpy as np


def clean_strokes(strokes: list[np.ndarray], min_step: float = 1e-4) -> list[np.ndarray]:
    """Drop repeated consecutive points and empty strokes; keep (K,2) float32 arrays."""
    out = []
    for s in strokes:
        s = np.asarray(s, dtype=np.float32).reshape(-1, 2)
        if len(s) == 0 or not np.isfinite(s).all():
            continue
        keep = np.ones(len(s), dtype=bool)
        keep[1:] = np.linalg.norm(np.diff(s, axis=0), axis=1) > min_step
        out.append(s[keep])
    return out


def normalise(
    strokes: list[np.ndarray], size: int, pen_width: float, fill: float = 0.8
) -> list[np.ndarray]:
    """Centre the drawing and scale its longer side to `fill` of the canvas less the pen."""
    strokes = clean_strokes(strokes)
    if not strokes:
        raise ValueError("the drawing has no strokes to normalise")
    pts = np.concatenate(strokes).astype(np.float64)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    extent = float(max(hi - lo))
    target = fill * size - 2.0 * pen_width
    scale = target / extent if extent > 1e-9 else 1.0
    centre = (lo + hi) / 2.0
    canvas_centre = (size - 1) / 2.0
    return [((s - centre) * scale + canvas_centre).astype(np.float32) for s in strokes]


def fit_inside(strokes: list[np.ndarray], size: int, pen_width: float) -> list[np.ndarray]:
    """Shrink about the canvas centre if augmentation pushed ink over the border.

    A clipped stroke would show an endpoint at the border that has no vertex label.
    """
    pts = np.concatenate(strokes)
    c = (size - 1) / 2.0
    room = c - pen_width - 1.0
    reach = float(np.abs(pts - c).max())
    if reach <= room:
        return strokes
    k = room / reach
    return [((s - c) * k + c).astype(np.float32) for s in strokes]
