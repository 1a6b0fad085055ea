"""The texture catalogue the applet offers: the bundled tone sets plus folders the user adds.

Loading and validation belong to `daemon.hatch.tam.load_texture_set`, the same function the
training data and the daemon use, so a folder the applet accepts is one the model can use.
Here we only name the problem for the user and check the contract: (4, H, W) uint8.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

TONES = 4  # textured tones between pure white and pure black in the six-tone scheme


class TextureError(ValueError):
    pass


def bundled_names() -> list[str]:
    """The names of the bundled texture sets (empty when the hatching data code is absent)."""
    try:
        from daemon.hatch.tam import TEXTURE_SETS
    except ImportError:
        return []
    if isinstance(TEXTURE_SETS, dict):
        return [str(k) for k in TEXTURE_SETS]
    return [str(getattr(s, "name", s)) for s in TEXTURE_SETS]


def load(name_or_folder: str) -> np.ndarray:
    """A (4, H, W) uint8 tone stack, or TextureError saying what is wrong and what to do."""
    try:
        from daemon.hatch.tam import load_texture_set
    except ImportError as exc:
        raise TextureError(f"texture sets are unavailable: {exc}") from None
    try:
        tones = load_texture_set(name_or_folder)
    except (ValueError, OSError) as exc:  # ImageError is a ValueError
        raise TextureError(str(exc)) from None
    tones = np.asarray(tones)
    if tones.dtype != np.uint8 or tones.ndim != 3 or tones.shape[0] != TONES:
        raise TextureError(
            f"{name_or_folder}: expected {TONES} tone images, got an array of shape "
            f"{tones.shape} and type {tones.dtype}"
        )
    return tones


def label(name_or_folder: str) -> str:
    """A short name for a thumbnail: the set's name, or a folder's last part."""
    if name_or_folder in bundled_names():
        return name_or_folder
    return Path(name_or_folder).name or name_or_folder
