"""The light picker: the sky's hemisphere seen from above, with the camera at the bottom.

The dial follows the light convention of `daemon.hatch.light`: azimuth 0° points to the
camera's right (the dial's right), 90° away from the camera (the dial's top); elevation is
0° on the rim (the horizon) and 90° in the middle (overhead), equally spaced in between so
every elevation is as easy to hit. Drag or click to set the light; arrow keys nudge it
(Shift for 1° steps); the numeric fields beside the dial take exact values.
"""

from __future__ import annotations

import math
import tkinter as tk
from collections.abc import Callable

from daemon.hatch.light import ELEVATION_RANGE, angles_from_camera_vector, light_vector_camera

STEP, FINE_STEP = 5.0, 1.0
EL_MIN, EL_MAX = ELEVATION_RANGE

ChangeHandler = Callable[[float, float, bool], None]  # azimuth, elevation, still dragging


def dial_xy(azimuth: float, elevation: float, centre: float, radius: float) -> tuple[float, float]:
    """Canvas position of a light. The dial is the camera-relative ground plane seen from
    above (x right, y away = up on screen); the rim is the horizon, the centre overhead."""
    right, away, _ = light_vector_camera(azimuth % 360.0, 0.0)
    r = radius * (1.0 - elevation / EL_MAX)
    return centre + r * right, centre - r * away


def dial_angles(
    x: float, y: float, centre: float, radius: float, keep_azimuth: float = 0.0
) -> tuple[float, float]:
    """(azimuth, elevation) under a canvas point, to 0.1°; outside the rim is the horizon,
    and at the very centre the azimuth is kept (it is undefined there)."""
    dx, dy = x - centre, centre - y
    r = min(math.hypot(dx, dy), radius)
    elevation = EL_MAX * (1.0 - r / radius)
    azimuth = angles_from_camera_vector((dx, dy, 0.0))[0] if r > 0.5 else keep_azimuth
    return round(azimuth, 1) % 360.0, round(elevation, 1)


class LightDial(tk.Canvas):
    def __init__(self, master: tk.Misc, size: int = 220, on_change: ChangeHandler | None = None):
        super().__init__(
            master,
            width=size,
            height=size,
            background="#f4f1ea",
            highlightthickness=2,
            highlightcolor="#3d6fb6",
            takefocus=1,
            cursor="crosshair",
        )
        self.size = size
        self.centre = size / 2
        self.radius = size / 2 - 18
        self.azimuth = 135.0
        self.elevation = 40.0
        self.on_change = on_change
        self.dragging = False
        self._draw_static()
        self._handle = self.create_oval(0, 0, 0, 0, fill="#f2b01e", outline="#7a5200", width=2)
        self._ray = self.create_line(0, 0, 0, 0, fill="#7a5200", width=2, arrow=tk.FIRST)
        self._place()
        self.bind("<ButtonPress-1>", self._press)
        self.bind("<B1-Motion>", self._motion)
        self.bind("<ButtonRelease-1>", self._release)
        for key, d_az, d_el in (
            ("Left", -1, 0),
            ("Right", 1, 0),
            ("Up", 0, 1),
            ("Down", 0, -1),
        ):
            self.bind(f"<{key}>", lambda _e, a=d_az, b=d_el: self.nudge(a * STEP, b * STEP))
            self.bind(
                f"<Shift-{key}>",
                lambda _e, a=d_az, b=d_el: self.nudge(a * FINE_STEP, b * FINE_STEP),
            )

    # ---- geometry -----------------------------------------------------------------------

    def to_xy(self, azimuth: float, elevation: float) -> tuple[float, float]:
        return dial_xy(azimuth, elevation, self.centre, self.radius)

    def from_xy(self, x: float, y: float) -> tuple[float, float]:
        return dial_angles(x, y, self.centre, self.radius, self.azimuth)

    def _draw_static(self) -> None:
        c, r = self.centre, self.radius
        for el in (0, 30, 60):
            rr = r * (1 - el / EL_MAX)
            self.create_oval(
                c - rr, c - rr, c + rr, c + rr, outline="#b9b2a3", width=2 if el == 0 else 1
            )
            if el:
                self.create_text(c + 3, c - rr + 7, text=f"{el}°", fill="#8d8677", anchor="w")
        self.create_line(c - r, c, c + r, c, fill="#d6d0c3")
        self.create_line(c, c - r, c, c + r, fill="#d6d0c3")
        self.create_text(c + r + 2, c - 8, text="0°", fill="#6b6558", anchor="e")
        self.create_text(c, 8, text="90° away", fill="#6b6558")
        self.create_text(c - r + 2, c - 8, text="180°", fill="#6b6558", anchor="w")
        # The camera sits below the dial, looking up it.
        self.create_polygon(c - 8, c + r + 16, c + 8, c + r + 16, c, c + r + 6, fill="#555")
        self.create_text(c + 12, c + r + 11, text="camera", fill="#555", anchor="w")

    def _place(self) -> None:
        x, y = self.to_xy(self.azimuth, self.elevation)
        self.coords(self._handle, x - 9, y - 9, x + 9, y + 9)
        # The arrow points from the light to the centre: the way the light travels.
        self.coords(self._ray, self.centre, self.centre, x, y)

    # ---- input --------------------------------------------------------------------------

    def set_light(self, azimuth: float, elevation: float, notify: bool = False) -> None:
        self.azimuth = azimuth % 360.0
        self.elevation = min(EL_MAX, max(EL_MIN, elevation))
        self._place()
        if notify and self.on_change is not None:
            self.on_change(self.azimuth, self.elevation, self.dragging)

    def nudge(self, d_azimuth: float, d_elevation: float) -> str:
        self.set_light(self.azimuth + d_azimuth, self.elevation + d_elevation, notify=True)
        return "break"

    def _press(self, event: tk.Event) -> None:
        self.focus_set()
        self.dragging = True
        self.set_light(*self.from_xy(event.x, event.y), notify=True)

    def _motion(self, event: tk.Event) -> None:
        self.dragging = True
        self.set_light(*self.from_xy(event.x, event.y), notify=True)

    def _release(self, event: tk.Event) -> None:
        self.dragging = False
        self.set_light(*self.from_xy(event.x, event.y), notify=True)
