"""The plotting pipeline: read -> place -> optimise -> write, shared by the CLI, ops and demo."""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from daemon.plot.document import Document
from daemon.plot.gcode import Program, write_gcode
from daemon.plot.optimise import OptimiseOptions, optimise_document
from daemon.plot.placement import Placement, home_in_box, place
from daemon.plot.profiles import Profile
from daemon.plot.stats import Stats, compute_stats
from daemon.plot.svg import write_svg


@dataclass
class Prepared:
    profile: Profile
    placed: Document  # optimised, box coordinates
    before: Stats  # as read and placed, before optimisation
    after: Stats
    optimise_s: float
    home: np.ndarray = field(default_factory=lambda: np.zeros(2))
    input_key: str = ""  # set by callers that know the input bytes (see input_key())

    def program(self) -> Program:
        return write_gcode(self.placed, self.profile, meta={"stats": self.after.as_dict()})

    def svg(self) -> str:
        return write_svg(self.placed, self.profile)

    def summary(self) -> dict:
        return {
            "profile": self.profile.name,
            "before": self.before.as_dict(),
            "after": self.after.as_dict(),
            "optimise_s": round(self.optimise_s, 3),
        }


def prepare(
    doc: Document,
    profile: Profile,
    placement: Placement = Placement(),
    opts: OptimiseOptions = OptimiseOptions(),
) -> Prepared:
    placed = place(doc, profile, placement)
    home = home_in_box(profile)
    before = compute_stats(placed, profile, home)
    t0 = time.perf_counter()
    optimised = optimise_document(placed, home, opts)
    dt = time.perf_counter() - t0
    return Prepared(profile, optimised, before, compute_stats(optimised, profile, home), dt, home)


def input_key(data: bytes, profile: Profile, placement: Placement, opts: OptimiseOptions) -> str:
    """A hash of everything a program is made from, to recognise the same job on resume."""
    prof = asdict(profile)
    prof.pop("source", None)
    blob = {
        "data": hashlib.sha256(data).hexdigest(),
        "profile": prof,
        "placement": asdict(placement),
        "options": asdict(opts),
    }
    return hashlib.sha256(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()
