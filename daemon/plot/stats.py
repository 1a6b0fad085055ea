"""vpype-style statistics of a placed drawing, and a plot-time estimate from the profile.

Unlike vpype's ``stat``, pen-up length includes the legs from home to the first stroke and back
(per layer: each layer is a tour from home), because the machine travels them too.  The time
estimate plans every move like GRBL does: trapezoidal speed profiles at the profile's
acceleration, corner speeds from junction deviation, pen moves and dwells per stroke.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from daemon.plot.document import Document
from daemon.plot.profiles import Profile


@dataclass
class Stats:
    strokes: int
    segments: int
    pen_down_mm: float
    pen_up_mm: float
    pen_lifts: int
    draw_s: float
    travel_s: float
    pen_s: float

    @property
    def total_s(self) -> float:
        return self.draw_s + self.travel_s + self.pen_s

    def as_dict(self) -> dict[str, float | int]:
        d = asdict(self)
        d["total_s"] = self.total_s
        return {k: round(v, 3) if isinstance(v, float) else v for k, v in d.items()}

    def table(self) -> str:
        m, s = divmod(int(round(self.total_s)), 60)
        return (
            f"strokes {self.strokes}, segments {self.segments}, pen-down {self.pen_down_mm:.1f} mm, "
            f"pen-up {self.pen_up_mm:.1f} mm, lifts {self.pen_lifts}, "
            f"estimated time {m}:{s:02d} (draw {self.draw_s:.0f} s, travel {self.travel_s:.0f} s, "
            f"pen {self.pen_s:.0f} s)"
        )


def _trapezoid_time(length: float, v0: float, v1: float, vmax: float, acc: float) -> float:
    if length <= 0:
        return 0.0
    da = max(vmax * vmax - v0 * v0, 0.0) / (2 * acc)
    dd = max(vmax * vmax - v1 * v1, 0.0) / (2 * acc)
    if da + dd <= length:
        return (vmax - v0) / acc + (vmax - v1) / acc + (length - da - dd) / vmax
    vp = math.sqrt(max((2 * acc * length + v0 * v0 + v1 * v1) / 2, 0.0))
    return max(vp - v0, 0.0) / acc + max(vp - v1, 0.0) / acc


def polyline_time(points: np.ndarray, vmax: float, acc: float, jdev: float) -> float:
    """Seconds to run a polyline from rest to rest, with GRBL's junction-deviation corners."""
    seg = np.diff(points, axis=0)
    lengths = np.hypot(seg[:, 0], seg[:, 1])
    keep = lengths > 1e-9
    seg, lengths = seg[keep], lengths[keep]
    n = len(lengths)
    if n == 0:
        return 0.0
    unit = seg / lengths[:, None]
    # Junction speed limit between segment k-1 and k (GRBL planner.c).
    cos_t = -np.einsum("ij,ij->i", unit[:-1], unit[1:])
    cos_t = np.clip(cos_t, -1.0, 1.0)
    sin_half = np.sqrt(0.5 * (1.0 - cos_t))
    with np.errstate(divide="ignore", invalid="ignore"):
        vj = np.sqrt(acc * jdev * sin_half / np.maximum(1.0 - sin_half, 1e-12))
    vj = np.where(cos_t > 0.999999, 0.0, np.minimum(vj, vmax))
    entry = [0.0] + vj.tolist()  # entry speed of each segment
    exit_ = vj.tolist() + [0.0]
    L = lengths.tolist()
    # Backward then forward pass: speeds reachable within each segment's length.
    for k in range(n - 1, -1, -1):
        entry[k] = min(entry[k], math.sqrt(exit_[k] ** 2 + 2 * acc * L[k]))
        if k:
            exit_[k - 1] = entry[k]
    for k in range(n):
        exit_[k] = min(exit_[k], math.sqrt(entry[k] ** 2 + 2 * acc * L[k]))
        if k + 1 < n:
            entry[k + 1] = exit_[k]
    return sum(_trapezoid_time(L[k], entry[k], exit_[k], vmax, acc) for k in range(n))


def compute_stats(placed: Document, profile: Profile, home: np.ndarray) -> Stats:
    """Statistics of a placed (box-coordinate) document in its drawing order."""
    acc = profile.acceleration
    v_draw, v_travel = profile.draw_feed / 60.0, profile.travel_feed / 60.0
    strokes = segments = 0
    down = up = draw_s = travel_s = 0.0
    for layer in placed.layers:
        pos = home
        for s in layer.strokes:
            leg = float(np.hypot(*(s[0] - pos)))
            up += leg
            travel_s += _trapezoid_time(leg, 0.0, 0.0, v_travel, acc)
            d = np.diff(s, axis=0)
            down += float(np.hypot(d[:, 0], d[:, 1]).sum())
            draw_s += polyline_time(s, v_draw, acc, profile.junction_deviation)
            strokes += 1
            segments += len(s) - 1
            pos = s[-1]
        if layer.strokes:
            leg = float(np.hypot(*(home - pos)))
            up += leg
            travel_s += _trapezoid_time(leg, 0.0, 0.0, v_travel, acc)
    # One lift at the start (the preamble's pen up), then one lowering and lifting per stroke.
    pen_s = profile.pen_up_seconds() * (strokes + 1) + profile.pen_down_seconds() * strokes
    return Stats(strokes, segments, down, up, strokes, draw_s, travel_s, pen_s)
