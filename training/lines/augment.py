"""On-the-fly augmentation (§3.4.1) and the photometric variation of scanned sketches.

Geometry is applied to the vector strokes before rasterising, so the labels
(vertices, discs) stay exact: translation by up to 1/20 of the canvas, a
horizontal flip, rotation by up to 1/20 of a circle, scaling by up to 1/20.
Photometry (grey ink, off-white paper, paper noise, light blur) is applied to
the rendered image only; the labels come from the clean coverage.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from daemon.paper import level_paper  # the daemon's own step, not a copy of it


@dataclass(frozen=True)
class Geometry:
    shift: tuple[float, float]
    flip: bool
    angle: float  # radians
    scale: float


def random_geometry(rng: np.random.Generator, size: int) -> Geometry:
    return Geometry(
        shift=(
            float(rng.uniform(-size / 20, size / 20)),
            float(rng.uniform(-size / 20, size / 20)),
        ),
        flip=bool(rng.random() < 0.5),
        angle=float(rng.uniform(-2 * np.pi / 20, 2 * np.pi / 20)),
        scale=float(1.0 + rng.uniform(-1 / 20, 1 / 20)),
    )


def apply_geometry(strokes: list[np.ndarray], geo: Geometry, size: int) -> list[np.ndarray]:
    c = (size - 1) / 2.0
    cos, sin = np.cos(geo.angle), np.sin(geo.angle)
    m = geo.scale * np.array([[cos, -sin], [sin, cos]])
    if geo.flip:
        m = m @ np.array([[-1.0, 0.0], [0.0, 1.0]])
    shift = np.asarray(geo.shift)
    return [(((s - c) @ m.T) + c + shift).astype(np.float32) for s in strokes]


@dataclass(frozen=True)
class Photometry:
    paper: float  # paper brightness, 0..1
    ink: float  # ink darkness at full coverage, 0..1
    noise: float  # per-pixel noise sigma, 0..1 scale
    texture: float  # low-frequency paper texture amplitude
    blur: float  # Gaussian blur sigma in pixels (0 = none)


CLEAN = Photometry(paper=1.0, ink=1.0, noise=0.0, texture=0.0, blur=0.0)


FAINT_INK = (0.15, 0.55)  # ink darkness of a light pencil sketch (the usual range: 0.55-1)
LIT_STRENGTH = (0.2, 0.55)  # how far a lamp dims the page at its darkest (training draws)


@dataclass(frozen=True)
class HardLooks:
    """Shares of drawings given a look the usual scan photometry lacks (0 = none).

    Their random draws come after the usual ones and only when a share is above 0, so with
    both at 0 a split's images are the ones it was always generated with."""

    faint_ink: float = 0.0  # a light pencil (FAINT_INK) on the usual paper, grain and blur
    # Photographed under a lamp (LIT_STRENGTH), then levelled as the vectoriser and the
    # hatcher level a page (daemon/paper.py): the net learns what levelling leaves behind.
    uneven_light: float = 0.0

    def __post_init__(self) -> None:
        for name in ("faint_ink", "uneven_light"):
            share = getattr(self, name)
            if not 0.0 <= share <= 1.0:
                raise ValueError(f"{name} = {share} is a share of the drawings: use 0..1")


USUAL = HardLooks()


def random_photometry(rng: np.random.Generator, faint_share: float = 0.0) -> Photometry:
    """A scan's look; with ``faint_share`` > 0, that share of drawings has faint ink (a light
    pencil on the same paper, grain and blur). The draws for ``faint_share`` = 0 are the ones
    the held-out splits were generated with, so their images never change."""
    photo = Photometry(
        paper=float(rng.uniform(0.82, 1.0)),
        ink=float(rng.uniform(0.55, 1.0)),
        noise=float(rng.uniform(0.0, 0.035)),
        texture=float(rng.uniform(0.0, 0.04)),
        blur=float(rng.uniform(0.3, 0.9)) if rng.random() < 0.5 else 0.0,
    )
    if faint_share > 0 and rng.random() < faint_share:
        photo = replace(photo, ink=float(rng.uniform(*FAINT_INK)))
    return photo


def shade(coverage: np.ndarray, photo: Photometry, rng: np.random.Generator) -> np.ndarray:
    """Turn ink coverage (0..1, per stroke darkness already folded in) into a uint8 scan."""
    h, w = coverage.shape
    paper = np.full((h, w), photo.paper, dtype=np.float32)
    if photo.texture > 0:
        tex = rng.normal(0.0, 1.0, (h // 8 + 2, w // 8 + 2)).astype(np.float32)
        tex = cv2.resize(tex, (w, h), interpolation=cv2.INTER_CUBIC)
        paper += photo.texture * tex
    img = paper * (1.0 - photo.ink * coverage)
    if photo.blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), photo.blur)
    if photo.noise > 0:
        img += rng.normal(0.0, photo.noise, (h, w)).astype(np.float32)
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


LIGHTING = ("lamp", "patchy")


def uneven_light(
    img: np.ndarray, strength: float, rng: np.random.Generator, kind: str = "lamp"
) -> np.ndarray:
    """A scan or photo under uneven light: the page dims to ``1 - strength`` at its darkest.

    "lamp": a lamp off to one side, the light falling off along a random direction and away
    from a random centre (a ramp and a vignette). "patchy": a smooth random field (a 4x4 grid
    of random levels, cubic-interpolated), as under several lights or a bent page. Not part
    of the training photometry: the vectoriser and the hatcher level the paper first
    (daemon/paper.py), and this is how their tests and benchmarks check that they do."""
    if kind not in LIGHTING:
        raise ValueError(f"lighting must be one of {LIGHTING}, got {kind!r}")
    h, w = img.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32) / max(h, w)
    if kind == "lamp":
        th = rng.uniform(0, 2 * np.pi)
        ramp = np.cos(th) * (xx - 0.5) + np.sin(th) * (yy - 0.5) + 0.5
        cx, cy = rng.uniform(0.2, 0.8, 2)
        fall = np.clip(0.6 * ramp + 0.4 * (np.hypot(xx - cx, yy - cy) / 0.7) ** 2, 0, 1)
    else:
        grid = rng.random((4, 4)).astype(np.float32)
        fall = cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        fall = (fall - fall.min()) / max(1e-6, float(fall.max() - fall.min()))
    return np.clip(img * (1.0 - strength * fall), 0, 255).astype(np.uint8)


def lit_and_levelled(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A scan under a lamp, as the vectoriser sees it once it has levelled the paper."""
    lit = uneven_light(img, float(rng.uniform(*LIT_STRENGTH)), rng, "lamp")
    return level_paper(lit)[0]
