"""The stroke document: polylines in millimetres on a page, grouped in layers.

Coordinates follow the page convention of SVG and vpype: origin at the page's top-left corner,
x to the right, y downwards.  Machine conventions (origin, Y flip, box) are applied only when a
profile places the document (see :mod:`daemon.plot.placement`).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

MM_PER_INCH = 25.4
CSS_PX_MM = MM_PER_INCH / 96.0  # one CSS pixel (SVG user unit at 96 DPI) in mm


class DocumentError(ValueError):
    """A drawing cannot be used as given (the message says why and what to do)."""


@dataclass
class Layer:
    name: str
    strokes: list[np.ndarray] = field(default_factory=list)  # each (K, 2) float64, K >= 2


@dataclass
class Document:
    """Layers of polylines in mm; ``width``/``height`` is the page in mm.

    ``physical`` says whether the drawing has a real size (SVG in mm, G-code) or only a pixel
    grid (a raster's graph), which placement fits into the machine's box by default.
    """

    layers: list[Layer]
    width: float
    height: float
    physical: bool = True
    source: str = ""

    # ---- construction ---------------------------------------------------------------------

    @classmethod
    def from_strokes(
        cls,
        strokes: Iterable[np.ndarray],
        width: float,
        height: float,
        physical: bool = True,
        layer: str = "1",
        source: str = "",
    ) -> Document:
        return cls([Layer(layer, clean_strokes(strokes))], width, height, physical, source)

    # ---- queries ---------------------------------------------------------------------------

    def strokes(self) -> Iterator[np.ndarray]:
        for layer in self.layers:
            yield from layer.strokes

    @property
    def stroke_count(self) -> int:
        return sum(len(layer.strokes) for layer in self.layers)

    @property
    def is_empty(self) -> bool:
        return self.stroke_count == 0

    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of all strokes; raises on an empty drawing."""
        if self.is_empty:
            raise DocumentError("the drawing is empty: it has no strokes to plot")
        pts = np.concatenate(list(self.strokes()))
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    def check(self) -> None:
        """Raise DocumentError on an empty drawing or non-finite coordinates."""
        if self.is_empty:
            raise DocumentError(
                f"the drawing{' ' + self.source if self.source else ''} is empty: "
                "it has no strokes to plot"
            )
        for li, layer in enumerate(self.layers):
            for si, s in enumerate(layer.strokes):
                if not np.all(np.isfinite(s)):
                    raise DocumentError(
                        f"stroke {si} of layer {layer.name!r} (#{li}) has NaN or infinite "
                        "coordinates; fix the input drawing"
                    )

    # ---- transforms ------------------------------------------------------------------------

    def transformed(self, scale: float, dx: float, dy: float) -> Document:
        """x' = scale * x + dx, y' = scale * y + dy (the page scales too)."""
        layers = [Layer(ly.name, [s * scale + (dx, dy) for s in ly.strokes]) for ly in self.layers]
        return Document(layers, self.width * scale, self.height * scale, self.physical, self.source)

    def map_strokes(self, fn) -> Document:
        """A copy with ``fn(list_of_strokes) -> list_of_strokes`` applied per layer."""
        layers = [Layer(ly.name, clean_strokes(fn(ly.strokes))) for ly in self.layers]
        return Document(layers, self.width, self.height, self.physical, self.source)


def clean_strokes(strokes: Iterable[np.ndarray]) -> list[np.ndarray]:
    """(K, 2) float64 copies; single points become zero-length segments (a dot is drawn)."""
    out = []
    for s in strokes:
        a = np.asarray(s, dtype=np.float64).reshape(-1, 2)
        if len(a) == 0:
            continue
        if len(a) == 1:
            a = np.repeat(a, 2, axis=0)
        out.append(a)
    return out
