"""Reading and writing images for every entry point (CLI, daemon ops, tests).

Pillow decodes what users actually have (16-bit and palette PNGs, CMYK JPEGs,
greyscale with alpha); everything is normalised to uint8 H x W x C, and errors
name the file and say what was wrong.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

# Decompression-bomb guard: refuse before decoding anything larger.
MAX_PIXELS = 20000 * 20000


class ImageError(ValueError):
    pass


def load_image(path: str | Path, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Decode `path` to uint8 H x W x C with C in (1, 3, 4)."""
    path = Path(path)
    if not path.exists():
        raise ImageError(f"{path}: no such file")
    if path.is_dir():
        raise ImageError(f"{path}: is a folder, not an image")
    Image.MAX_IMAGE_PIXELS = None  # we check the size ourselves, with a clearer message
    try:
        with Image.open(path) as im:
            w, h = im.size
            if w * h > max_pixels:
                raise ImageError(
                    f"{path}: {w}x{h} pixels is larger than the limit of {max_pixels} pixels; "
                    "scale it down or crop it first"
                )
            im.load()
            return pil_to_array(im)
    except UnidentifiedImageError:
        raise ImageError(
            f"{path}: not an image file Pillow can read (PNG, JPEG, TIFF, …)"
        ) from None
    except (OSError, SyntaxError) as exc:
        raise ImageError(f"{path}: the image is corrupt or truncated ({exc})") from None


def pil_to_array(im: Image.Image) -> np.ndarray:
    mode = im.mode
    if mode in ("I;16", "I;16B", "I;16L", "I"):
        arr = np.asarray(im, dtype=np.float64)
        peak = 65535.0 if arr.max(initial=0) > 255 else 255.0
        return np.clip(arr / peak * 255.0 + 0.5, 0, 255).astype(np.uint8)[:, :, None]
    if mode == "F":
        arr = np.asarray(im, dtype=np.float64)
        return np.clip(arr * 255.0 + 0.5, 0, 255).astype(np.uint8)[:, :, None]
    if mode in ("1", "L"):
        return np.asarray(im.convert("L"), dtype=np.uint8)[:, :, None]
    if mode == "LA" or mode == "La":
        return np.asarray(im.convert("LA"), dtype=np.uint8)[:, :, [0, 0, 0, 1]]
    if mode in ("P", "PA"):
        im = im.convert("RGBA" if "transparency" in im.info or mode == "PA" else "RGB")
    elif mode not in ("RGB", "RGBA"):
        im = im.convert("RGBA" if "A" in mode else "RGB")  # CMYK, YCbCr, LAB, …
    return np.asarray(im, dtype=np.uint8)


def to_gray_on_white(arr: np.ndarray) -> np.ndarray:
    """H x W x {1,3,4} uint8 -> H x W uint8 grey, alpha composited on white paper."""
    if arr.ndim == 2:
        return arr.astype(np.uint8)
    c = arr.shape[2]
    rgb = arr[:, :, :3].astype(np.float32) if c >= 3 else arr[:, :, :1].astype(np.float32)
    grey = rgb @ np.array([0.299, 0.587, 0.114], np.float32) if c >= 3 else rgb[:, :, 0]
    if c == 4:
        alpha = arr[:, :, 3].astype(np.float32) / 255.0
        grey = grey * alpha + 255.0 * (1.0 - alpha)
    return np.clip(grey + 0.5, 0, 255).astype(np.uint8)


def save_png(path: str | Path, arr: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arr = np.asarray(arr)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    Image.fromarray(arr.astype(np.uint8)).save(path)
    return path
