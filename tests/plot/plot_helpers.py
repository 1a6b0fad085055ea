"""Shared helpers for the plotting tests (not a test module)."""

from __future__ import annotations

import re

import numpy as np

from daemon.plot.document import Document
from daemon.plot.gcode import Program
from daemon.plot.pipeline import prepare
from daemon.plot.profiles import load_profile


def sketch(n: int, seed: int = 0, box: float = 60.0) -> list[np.ndarray]:
    """Sketch-like random strokes: short random walks of 2-11 points."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        k = int(rng.integers(2, 12))
        p0 = rng.random(2) * box
        steps = rng.normal(0, 1.5, (k - 1, 2))
        out.append(np.clip(np.vstack([p0, p0 + np.cumsum(steps, 0)]), 0, box))
    return out


def program_for(n: int = 40, profile: str = "grbl-servo", seed: int = 0) -> Program:
    doc = Document.from_strokes(sketch(n, seed), 64, 64)
    return prepare(doc, load_profile(profile)).program()


def as_grbl_sees_it(line: str) -> str:
    """GRBL's protocol layer: comments and whitespace dropped, upper case."""
    line = re.sub(r"\([^)]*\)|;.*$", "", line)
    return re.sub(r"\s+", "", line).upper()


def pen_is_up(emu, profile: str) -> bool:
    prof = load_profile(profile)
    if prof.pen_kind == "servo":
        # The last servo position commanded; a final M5 only stops the PWM (the pen stays up).
        return abs(emu.spindle_speed - float(prof.pen["s_up"])) < 1e-6
    z = emu.pos[2]
    up, down = float(prof.pen["z_up"]), float(prof.pen["z_down"])
    return abs(z - up) < abs(z - down)
