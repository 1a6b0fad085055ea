"""G-code writer: a placed drawing -> lines of G-code from a profile's templates.

Each line carries the machine state after it (position, pen down or up), so a plot that was
interrupted can resume at any line: :meth:`Program.resume_prelude` re-issues the modal state,
lifts the pen, travels to where the machine was and lowers the pen if it was down.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field

import numpy as np

from daemon.plot.document import Document
from daemon.plot.placement import to_machine
from daemon.plot.profiles import MAX_LINE, Profile, ProfileError


@dataclass(frozen=True)
class LineState:
    x: float  # machine mm after the line
    y: float
    pen_down: bool


@dataclass
class Program:
    lines: list[str]
    states: list[LineState]
    profile: Profile
    meta: dict = field(default_factory=dict)

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.text().encode()).hexdigest()

    def resume_prelude(self, start: int) -> list[str]:
        """Lines that bring a freshly reset machine to the state before line ``start``."""
        if start <= 0:
            return []
        p = self.profile
        st = self.states[min(start, len(self.states)) - 1]
        f = p.fmt
        out = p.render("modal") + p.render("pen_up")
        out += p.render("travel", x=f(st.x / p.unit_scale), y=f(st.y / p.unit_scale))
        if st.pen_down:
            out += p.render("pen_down")
        return out

    def line_costs(self) -> list[float]:
        """Estimated seconds per line (moves at their feed, dwells), for progress ETAs."""
        p = self.profile
        out = []
        prev = (p.home[0], p.home[1])
        for line, st in zip(self.lines, self.states, strict=True):
            d = ((st.x - prev[0]) ** 2 + (st.y - prev[1]) ** 2) ** 0.5
            feed = p.draw_feed if st.pen_down else p.travel_feed
            t = d / feed * 60.0
            m = _DWELL.search(line)
            if m:
                t += float(m.group(1))
            out.append(t + 1e-3)
            prev = (st.x, st.y)
        return out


_DWELL = re.compile(r"\bG0*4\b.*?P([\d.]+)")


def write_gcode(placed: Document, profile: Profile, meta: dict | None = None) -> Program:
    """G-code for a placed (box-coordinate) document; every line is at most 80 characters."""
    if profile.format != "gcode":
        raise ProfileError(
            f"profile {profile.name!r} writes {profile.format.upper()}, not G-code; "
            "use `dhi svg` or a G-code profile (see `dhi profiles`)"
        )
    lines: list[str] = []
    states: list[LineState] = []
    f, k = profile.fmt, profile.unit_scale
    pos = (float(profile.home[0]), float(profile.home[1]))
    pen = False

    def emit(new: list[str], pen_down: bool) -> None:
        lines.extend(new)
        states.extend([LineState(pos[0], pos[1], pen_down)] * len(new))

    emit(profile.render("document_start"), False)
    for layer in placed.layers:
        for s in layer.strokes:
            # Round to the written precision first, so repeated points emit no empty moves.
            m = drop_repeats(np.round(to_machine(s, profile) / k, profile.decimals))
            pos = (float(m[0, 0]) * k, float(m[0, 1]) * k)
            emit(profile.render("travel", x=f(m[0, 0]), y=f(m[0, 1])), False)
            emit(profile.render("pen_down"), True)
            pen = True
            for x, y in m[1:]:
                pos = (float(x) * k, float(y) * k)
                emit(profile.render("draw", x=f(x), y=f(y)), True)
            emit(profile.render("pen_up"), False)
            pen = False
    pos = (float(profile.home[0]), float(profile.home[1]))
    emit(profile.render("document_end"), pen)
    too_long = [ln for ln in lines if len(ln) > MAX_LINE]
    if too_long:  # templates were checked; this guards huge coordinates
        raise ProfileError(
            f"a G-code line has {len(too_long[0])} characters (GRBL's limit is {MAX_LINE}): "
            f"{too_long[0][:40]}...; lower the profile's decimals"
        )
    return Program(lines, states, profile, meta or {})


def drop_repeats(points: np.ndarray) -> np.ndarray:
    """Consecutive identical points (after rounding) add lines but no motion."""
    keep = np.ones(len(points), dtype=bool)
    keep[1:] = np.any(np.diff(points, axis=0) != 0, axis=1)
    return points[keep]
