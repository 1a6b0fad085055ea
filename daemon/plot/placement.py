"""Placement: put a document's page into a profile's drawing box (scale, fit, margins, checks).

Placed strokes are in *box coordinates*: mm from the box's top-left corner, y down, so the SVG
writer uses them as they are and the G-code writer only adds the origin and the Y flip.  The
flip is about the box (the machine's page), never the drawing's bounding box, so a drawing
keeps its place on the paper whatever its extent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from daemon.plot.document import Document, DocumentError
from daemon.plot.profiles import Profile

EPS = 1e-6


@dataclass(frozen=True)
class Placement:
    scale: float = 1.0  # extra user scale applied before fitting/placing
    fit: bool = False  # scale the drawing's bounding box into the box (minus margins)
    margin: float | None = None  # mm; None = the profile's margin
    offset: tuple[float, float] = (0.0, 0.0)  # mm, added after placing


def _fit(doc: Document, lo: np.ndarray, hi: np.ndarray, box: tuple[float, float], margin: float):
    span = np.maximum(hi - lo, EPS)
    avail = np.array(box, dtype=float) - 2 * margin
    if np.any(avail <= 0):
        raise DocumentError(f"a margin of {margin} mm leaves no room in the {box[0]}x{box[1]} box")
    k = float(np.min(avail / span))
    centre_in = (lo + hi) / 2
    centre_out = np.array(box, dtype=float) / 2
    d = centre_out - centre_in * k
    return doc.transformed(k, float(d[0]), float(d[1]))


def place(doc: Document, profile: Profile, how: Placement = Placement()) -> Document:
    """The document in box coordinates; raises DocumentError if it does not fit the box."""
    doc.check()
    margin = profile.margin if how.margin is None else how.margin
    if how.scale <= 0 or not np.isfinite(how.scale):
        raise DocumentError(f"scale must be a positive number, got {how.scale}")
    placed = doc.transformed(how.scale, 0.0, 0.0) if how.scale != 1.0 else doc
    if how.fit:
        x0, y0, x1, y1 = placed.bounds()
        placed = _fit(placed, np.array([x0, y0]), np.array([x1, y1]), profile.box, margin)
    elif not doc.physical:
        # A raster drawing has no size of its own: its whole page fills the box.
        placed = _fit(
            placed, np.zeros(2), np.array([placed.width, placed.height]), profile.box, margin
        )
    else:
        placed = placed.transformed(1.0, margin, margin) if margin else placed
    if how.offset != (0.0, 0.0):
        placed = placed.transformed(1.0, how.offset[0], how.offset[1])
    placed.width, placed.height = profile.box
    check_in_box(placed, profile)
    return placed


def check_in_box(placed: Document, profile: Profile) -> None:
    w, h = profile.box
    x0, y0, x1, y1 = placed.bounds()
    if x0 < -EPS or y0 < -EPS or x1 > w + EPS or y1 > h + EPS:
        outside = sum(
            1
            for s in placed.strokes()
            if s[:, 0].min() < -EPS or s[:, 1].min() < -EPS
            or s[:, 0].max() > w + EPS or s[:, 1].max() > h + EPS
        )  # fmt: skip
        raise DocumentError(
            f"{outside} stroke(s) reach outside the {w:g}x{h:g} mm box of profile {profile.name} "
            f"(the drawing spans x {x0:.1f}..{x1:.1f}, y {y0:.1f}..{y1:.1f} mm from the box's "
            "top-left corner); pass --fit to scale it into the box, or use --scale or a "
            "profile with a bigger box"
        )


def to_machine(points: np.ndarray, profile: Profile) -> np.ndarray:
    """Box coordinates (mm, y down) -> machine coordinates (mm, y up when flip_y)."""
    ox, oy = profile.origin
    out = np.empty_like(points, dtype=np.float64)
    out[:, 0] = points[:, 0] + ox
    out[:, 1] = (profile.box[1] - points[:, 1] if profile.flip_y else points[:, 1]) + oy
    return out


def home_in_box(profile: Profile) -> np.ndarray:
    """The machine home expressed in box coordinates (the start of the pen-up tour)."""
    hx, hy = profile.home
    ox, oy = profile.origin
    y = profile.box[1] - (hy - oy) if profile.flip_y else hy - oy
    return np.array([hx - ox, y], dtype=np.float64)
