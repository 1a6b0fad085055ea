"""numpy arrays <-> Tk photo images, and the small image sums the applet's panes need.

Tk 8.6 decodes binary PGM/PPM data natively, so a whole frame goes to the photo as one
byte string (about 1 ms at 256²) instead of one `put` per pixel row.
"""

from __future__ import annotations

import tkinter as tk

import cv2
import numpy as np


def pnm_bytes(arr: np.ndarray) -> bytes:
    """H×W (grey) or H×W×{1,3,4} uint8 as binary PGM/PPM; alpha is composited on white."""
    arr = np.ascontiguousarray(arr)
    if arr.dtype != np.uint8:
        raise ValueError(f"expected a uint8 image, got {arr.dtype}")
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim == 3 and arr.shape[2] == 4:
        arr = over_white(arr)
    if arr.ndim == 2:
        h, w = arr.shape
        return b"P5 %d %d 255\n" % (w, h) + arr.tobytes()
    if arr.ndim == 3 and arr.shape[2] == 3:
        h, w, _ = arr.shape
        return b"P6 %d %d 255\n" % (w, h) + np.ascontiguousarray(arr).tobytes()
    raise ValueError(f"expected H×W or H×W×{{1,3,4}}, got shape {arr.shape}")


def show(photo: tk.PhotoImage, arr: np.ndarray) -> None:
    """Replace the photo's pixels (and size) with `arr`."""
    # Width and height 0 let the photo take the data's size (a set size would clip it).
    photo.configure(width=0, height=0, data=pnm_bytes(arr), format="PPM")


def new_photo(master: tk.Misc, arr: np.ndarray) -> tk.PhotoImage:
    return tk.PhotoImage(master=master, data=pnm_bytes(arr), format="PPM")


def over_white(rgba: np.ndarray) -> np.ndarray:
    alpha = rgba[:, :, 3:4].astype(np.float32) / 255.0
    rgb = rgba[:, :, :3].astype(np.float32)
    return (rgb * alpha + 255.0 * (1.0 - alpha) + 0.5).astype(np.uint8)


def to_rgb(arr: np.ndarray) -> np.ndarray:
    """Any H×W / H×W×{1,3,4} uint8 image as H×W×3 (alpha over white paper)."""
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.shape[2] == 1:
        return np.repeat(arr, 3, axis=2)
    if arr.shape[2] == 4:
        return over_white(arr)
    return arr[:, :, :3]


def fit(arr: np.ndarray, max_w: int, max_h: int) -> np.ndarray:
    """Scale down (never up) to fit a max_w × max_h box, keeping the aspect ratio."""
    h, w = arr.shape[:2]
    scale = min(max_w / w, max_h / h, 1.0)
    if scale >= 1.0:
        return arr
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    out = cv2.resize(arr, size, interpolation=cv2.INTER_AREA)
    return out[:, :, None] if arr.ndim == 3 and out.ndim == 2 else out


def composite(contour: np.ndarray, layer: np.ndarray) -> np.ndarray:
    """The hatch op's RGBA layer over the contour drawing, as the artist sees it in GIMP."""
    base = to_rgb(contour).astype(np.float32)
    if layer.ndim == 3 and layer.shape[2] == 4 and layer.shape[:2] == base.shape[:2]:
        alpha = layer[:, :, 3:4].astype(np.float32) / 255.0
        ink = layer[:, :, :3].astype(np.float32)
        return (base * (1.0 - alpha) + ink * alpha + 0.5).astype(np.uint8)
    # A layer of another size or without alpha: show it as it is.
    return to_rgb(layer)


def texture_strip(tones: np.ndarray, tile: int = 36) -> np.ndarray:
    """A thumbnail of a (T, H, W) tone stack: one square crop per tone, side by side."""
    crops = []
    for tone in tones:
        side = min(tone.shape[0], tone.shape[1], 4 * tile)
        crop = np.ascontiguousarray(tone[:side, :side])
        crops.append(cv2.resize(crop, (tile, tile), interpolation=cv2.INTER_AREA))
    gap = np.full((tile, 2), 160, np.uint8)
    parts: list[np.ndarray] = []
    for i, c in enumerate(crops):
        if i:
            parts.append(gap)
        parts.append(c)
    return np.hstack(parts)


def read_back(photo: tk.PhotoImage) -> np.ndarray:
    """The photo's pixels as Tk holds them, H×W×3 uint8 (slow: for tests and checks)."""
    tcl = photo.tk
    rows = tcl.splitlist(tcl.call(photo, "data"))
    return np.array(
        [
            [(int(c[1:3], 16), int(c[3:5], 16), int(c[5:7], 16)) for c in tcl.splitlist(row)]
            for row in rows
        ],
        np.uint8,
    ).reshape(len(rows), -1, 3)
