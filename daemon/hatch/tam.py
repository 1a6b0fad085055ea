"""Tonal art maps (thesis §4.4.3): the hatching texture catalogue and the TAM renderer.

Six-tone cel shading: tone 0 is pure white (paper), tones 1..4 are hatching textures light
to dark, tone 5 is pure black (ink). Eq. 4.1, TAM(f) = ∏_{i : b_i <= P(f)} τ_i(f), is applied
with nesting: a pixel of tone k shows every stroke of tones 1..k. For 8-bit ink we take the
minimum over those tones, which is the product for binary ink and leaves already nested
textures (such as ours) unchanged, while still nesting a user's independently scanned ones.

The catalogue is procedural and committed (`textures/<set>/tone1..4.png`, 256² tileable):
strokes are jittered, slightly bent, of varying length, with a pressure taper, placed by a
best-of-candidates rule that favours empty paper (after Praun et al. 2001), and darker tones
add cross-hatching. Regenerate with `python -m daemon.hatch.tam --generate`.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from daemon.imageio import ImageError, load_image, save_png, to_gray_on_white

TEXTURE_DIR = Path(__file__).resolve().parent / "textures"
N_TONES = 6
WHITE, BLACK = 0, 5
TEXTURED_TONES = 4
TILE = 256
MIN_TEXTURE_SIDE = 32
MAX_TEXTURE_SIDE = 4096
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")


class TextureError(ValueError):
    """A texture set that cannot be used; the message says what to fix."""


@dataclass(frozen=True)
class HatchStyle:
    """How one texture set draws its strokes."""

    angles: tuple[float, float, float, float]  # stroke direction added at tones 1..4 (degrees)
    darkness: tuple[float, float, float, float]  # mean ink coverage reached at tones 1..4
    width: float  # stroke width in pixels at full pressure
    length: tuple[float, float]  # stroke length as a fraction of the tile
    angle_jitter: float = 3.0  # degrees (sd)
    bend: float = 0.012  # sagitta as a fraction of the length (sd)
    wobble: float = 0.5  # low-frequency wobble amplitude in pixels
    ink: tuple[float, float] = (0.75, 1.0)  # per-stroke darkness
    candidates: int = 8


TEXTURE_SETS: dict[str, HatchStyle] = {
    "diagonal": HatchStyle(
        angles=(45, 45, -45, 0), darkness=(0.07, 0.15, 0.26, 0.40), width=1.7, length=(0.35, 0.9)
    ),
    "vertical": HatchStyle(
        angles=(88, 88, 2, 45),
        darkness=(0.06, 0.14, 0.25, 0.38),
        width=1.4,
        length=(0.5, 1.0),
        angle_jitter=2.0,
        bend=0.008,
    ),
    "fine_cross": HatchStyle(
        angles=(30, 120, 75, -15),
        darkness=(0.06, 0.14, 0.24, 0.37),
        width=1.0,
        length=(0.3, 0.8),
        ink=(0.6, 0.95),
    ),
    "loose": HatchStyle(
        angles=(60, 60, -30, 15),
        darkness=(0.07, 0.16, 0.27, 0.40),
        width=2.1,
        length=(0.18, 0.5),
        angle_jitter=7.0,
        bend=0.04,
        wobble=1.2,
    ),
    "charcoal": HatchStyle(
        angles=(20, 20, 110, 65),
        darkness=(0.08, 0.17, 0.28, 0.41),
        width=2.8,
        length=(0.12, 0.32),
        angle_jitter=9.0,
        bend=0.03,
        wobble=0.8,
        ink=(0.45, 0.85),
    ),
}


# ---- generation -------------------------------------------------------------------------------


def _stroke_polygon(
    rng: np.random.Generator,
    style: HatchStyle,
    angle_deg: float,
    centre: np.ndarray,
    tile: int,
    ss: int,
) -> np.ndarray:
    """A tapered, bent, wobbly stroke as a closed polygon in super-sampled pixels."""
    length = rng.uniform(*style.length) * tile
    theta = math.radians(angle_deg + rng.normal(0.0, style.angle_jitter))
    d = np.array([math.cos(theta), -math.sin(theta)])  # image y points down
    n = np.array([-d[1], d[0]])
    s = np.linspace(0.0, 1.0, 24)
    sag = rng.normal(0.0, style.bend) * length
    phase, freq = rng.uniform(0, 2 * math.pi), rng.uniform(0.5, 1.5)
    offset = 4.0 * sag * s * (1.0 - s) + style.wobble * np.sin(2 * math.pi * freq * s + phase)
    centre_line = centre + (s[:, None] - 0.5) * length * d + offset[:, None] * n
    # Pressure: thin at both ends, a slightly heavier start, as a pen lands and lifts.
    width = (
        style.width
        * rng.uniform(0.8, 1.2)
        * (0.25 + 0.75 * np.sin(math.pi * s) ** 0.5)
        * (1.1 - 0.2 * s)
    )
    left = centre_line + (width / 2)[:, None] * n
    right = centre_line - (width / 2)[:, None] * n
    return np.vstack([left, right[::-1]]) * ss


def generate_texture_set(style: HatchStyle, seed: int, tile: int = TILE) -> np.ndarray:
    """(4, tile, tile) uint8 nested hatching tones, light to dark, tileable (toroidal)."""
    rng = np.random.default_rng(seed)
    ss = 2  # draw at 2x and area-downsample: anti-aliased strokes
    big = tile * ss
    ink = np.zeros((big, big), np.float32)  # 0 = paper, 1 = full ink
    tones = []
    for k in range(TEXTURED_TONES):
        target = style.darkness[k]
        angle = style.angles[k]
        count = 0
        while True:
            small = cv2.resize(ink, (tile // 4, tile // 4), interpolation=cv2.INTER_AREA)
            if small.mean() >= target or count > 20000:
                break
            pad = np.pad(small, 8, mode="wrap")  # the tile is a torus
            density = cv2.GaussianBlur(pad, (0, 0), 2.0)[8:-8, 8:-8]
            for _ in range(12):  # a batch of strokes per density update
                cands = rng.uniform(0, tile, size=(style.candidates, 2))
                idx = (cands / 4).astype(int) % (tile // 4)
                best = cands[int(np.argmin(density[idx[:, 1], idx[:, 0]]))]
                poly = _stroke_polygon(rng, style, angle, best, tile, ss)
                alpha = rng.uniform(*style.ink)
                _draw_toroidal(ink, poly, alpha)
                count += 1
        tones.append(cv2.resize(1.0 - ink, (tile, tile), interpolation=cv2.INTER_AREA))
    return np.clip(np.stack(tones) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _draw_toroidal(ink: np.ndarray, poly: np.ndarray, alpha: float) -> None:
    """Ink the polygon on a torus: multiply (1 - ink) by (1 - alpha·coverage), wrapping edges."""
    size = ink.shape[0]
    lo = np.floor(poly.min(axis=0)).astype(int) - 2
    hi = np.ceil(poly.max(axis=0)).astype(int) + 2
    w, h = hi - lo
    patch = np.zeros((h, w), np.uint8)
    cv2.fillPoly(patch, [np.round((poly - lo) * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
    cover = patch.astype(np.float32) * (alpha / 255.0)
    ys = (np.arange(lo[1], hi[1]) % size)[:, None]
    xs = (np.arange(lo[0], hi[0]) % size)[None, :]
    ink[ys, xs] = 1.0 - (1.0 - ink[ys, xs]) * (1.0 - cover)


def write_catalogue(out: Path = TEXTURE_DIR) -> list[Path]:
    written = []
    for k, (name, style) in enumerate(TEXTURE_SETS.items()):
        tones = generate_texture_set(style, seed=1000 + k)
        for i in range(TEXTURED_TONES):
            written.append(save_png(out / name / f"tone{i + 1}.png", tones[i]))
    return written


# ---- loading ----------------------------------------------------------------------------------


def texture_set_names() -> list[str]:
    return list(TEXTURE_SETS)


def _image_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def load_texture_set(name_or_folder: str | Path) -> np.ndarray:
    """(4, H, W) uint8: the four textured tones, light to dark.

    A catalogue name (see TEXTURE_SETS) or a folder of scanned textures: either files named
    tone1..tone4 (any image suffix), or exactly four images, which are then ordered by darkness.
    """
    key = str(name_or_folder)
    if key in TEXTURE_SETS and not Path(key).is_dir():
        folder = TEXTURE_DIR / key
        if not folder.is_dir():
            raise TextureError(
                f"texture set {key!r} is not generated yet; run `python -m daemon.hatch.tam --generate`"
            )
    else:
        folder = Path(key)
        if not folder.exists():
            raise TextureError(
                f"texture {key!r} is neither a catalogue set ({', '.join(TEXTURE_SETS)}) nor a folder"
            )
        if not folder.is_dir():
            raise TextureError(
                f"texture folder {folder} is a file; give a folder with tone1..tone4 images"
            )
    files = _image_files(folder)
    named = {p.stem.lower(): p for p in files}
    wanted = [f"tone{i}" for i in range(1, TEXTURED_TONES + 1)]
    by_name = all(w in named for w in wanted)
    if by_name:
        chosen = [named[w] for w in wanted]
    elif len(files) == TEXTURED_TONES:
        chosen = files
    else:
        missing = [w for w in wanted if w not in named]
        raise TextureError(
            f"texture folder {folder} needs {TEXTURED_TONES} hatching images, light to dark: "
            f"tone1..tone4 (missing {', '.join(missing)}) or exactly four images; "
            f"it has {len(files)} image file(s)"
        )
    images = []
    for path in chosen:
        try:
            arr = load_image(path, max_pixels=MAX_TEXTURE_SIDE * MAX_TEXTURE_SIDE)
        except ImageError as exc:
            raise TextureError(f"texture image {exc}") from None
        h, w = arr.shape[:2]
        if min(h, w) < MIN_TEXTURE_SIDE or max(h, w) > MAX_TEXTURE_SIDE:
            raise TextureError(
                f"texture image {path} is {w}x{h}; each side must be {MIN_TEXTURE_SIDE}..{MAX_TEXTURE_SIDE} px"
            )
        images.append(to_gray_on_white(arr))
    shapes = {im.shape for im in images}
    if len(shapes) != 1:
        sizes = ", ".join(
            f"{p.name} {im.shape[1]}x{im.shape[0]}" for p, im in zip(chosen, images, strict=True)
        )
        raise TextureError(f"texture images in {folder} must all have the same size; got {sizes}")
    means = [float(im.mean()) for im in images]
    if not by_name:
        order = np.argsort(means)[::-1]
        images = [images[i] for i in order]
        means = [means[i] for i in order]
    else:
        for i in range(1, TEXTURED_TONES):
            if means[i] > means[i - 1] + 1.0:
                raise TextureError(
                    f"texture tone{i + 1} in {folder} is lighter than tone{i} "
                    f"(mean grey {means[i]:.0f} > {means[i - 1]:.0f}); tones must go light to dark"
                )
    return np.stack(images).astype(np.uint8)


# ---- rendering --------------------------------------------------------------------------------


def tam_render(
    tone_index_map: np.ndarray, textures: np.ndarray, offset: tuple[int, int] = (0, 0)
) -> np.ndarray:
    """H x W uint8 hatching: tone 0 white, 1..4 the nested textures (tiled in screen space
    from `offset`, the texture's random origin), 5 black."""
    tone = np.asarray(tone_index_map)
    if tone.ndim != 2:
        raise ValueError(f"tone_index_map must be H x W, got shape {tone.shape}")
    if tone.size and (tone.min() < 0 or tone.max() >= N_TONES):
        raise ValueError(
            f"tone indices must be in 0..{N_TONES - 1}, got {tone.min()}..{tone.max()}"
        )
    tex = np.asarray(textures)
    if tex.ndim != 3 or tex.shape[0] != TEXTURED_TONES or tex.dtype != np.uint8:
        raise ValueError(f"textures must be (4, H, W) uint8, got {tex.shape} {tex.dtype}")
    h, w = tone.shape
    th, tw = tex.shape[1:]
    rows = (np.arange(h) + int(offset[0])) % th
    cols = (np.arange(w) + int(offset[1])) % tw
    tiled = tex[:, rows[:, None], cols[None, :]]  # (4, h, w)
    nested = np.minimum.accumulate(tiled, axis=0)  # tone k carries every stroke of tones 1..k
    out = np.full((h, w), 255, np.uint8)
    for k in range(1, TEXTURED_TONES + 1):
        sel = tone == k
        out[sel] = nested[k - 1][sel]
    out[tone == BLACK] = 0
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="the hatching texture catalogue")
    parser.add_argument(
        "--generate", action="store_true", help="(re)generate textures/<set>/tone*.png"
    )
    parser.add_argument("--out", type=Path, default=TEXTURE_DIR)
    args = parser.parse_args(argv)
    if not args.generate:
        for name in TEXTURE_SETS:
            print(name)
        return 0
    for path in write_catalogue(args.out):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
