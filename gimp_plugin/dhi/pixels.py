"""Pixel and layer conversions for the GIMP plug-in, in pure Python over `bytes`.

GEGL hands the plug-in raw bytes in a babl format we choose ("Y'A u8",
"R'G'B'A u8", "Y u8" for the selection), so babl already converts every layer
type and precision (8/16/32-bit integer, half and float, linear or perceptual,
grey or RGB) to 8-bit perceptual values. What is left is done here without numpy:

- compositing straight alpha on white (a transparent pixel is paper, not ink);
- multiplying alpha by the selection mask (pixels outside a feathered or
  non-rectangular selection count as paper too);
- turning a grey result into ink on a transparent layer (alpha = 255 - grey), so
  the new layer laid over white shows exactly the daemon's image;
- checking sizes against the daemon's limits before anything big is read.

Per-pixel arithmetic uses 64 Ki-entry lookup tables indexed by a pair of bytes
viewed as one native 16-bit integer: `bytes(map(lut.__getitem__, pairs))` runs
in C and handles a 1024² layer in tens of milliseconds.
"""

from __future__ import annotations

import sys
from array import array
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache

__all__ = [
    "FORMAT_GRAY_ALPHA",
    "FORMAT_MASK",
    "FORMAT_RGBA",
    "Region",
    "SizeError",
    "apply_mask",
    "check_size",
    "composite_on_white",
    "deinterleave",
    "gray_to_gray_alpha",
    "gray_to_ink",
    "gray_to_ink_rgba",
    "ink_fraction",
    "interleave",
    "rgb_to_rgba",
]

# babl format names the plug-in reads and writes (perceptual 8-bit, straight alpha).
FORMAT_GRAY_ALPHA = "Y'A u8"
FORMAT_RGBA = "R'G'B'A u8"
FORMAT_MASK = "Y u8"  # selection coverage is linear, not perceptual


class SizeError(ValueError):
    """A region too large to send; the message says how to make it smaller."""


@dataclass(frozen=True)
class Region:
    """The part of a layer an action works on.

    `x, y` are in the layer's own coordinates (as `mask_intersect` returns them);
    `image_x, image_y` place the region on the canvas (layer offsets added).
    """

    x: int
    y: int
    width: int
    height: int
    offset_x: int = 0
    offset_y: int = 0

    @property
    def image_x(self) -> int:
        return self.offset_x + self.x

    @property
    def image_y(self) -> int:
        return self.offset_y + self.y

    @property
    def pixels(self) -> int:
        return self.width * self.height

    def describe(self) -> str:
        return f"{self.width}×{self.height} at ({self.image_x}, {self.image_y})"


def check_size(width: int, height: int, max_pixels: int, max_side: int = 0, what: str = "") -> None:
    """Refuse a region over the daemon's pixel limit (or a side limit) with what to do."""
    what = what or "the layer (or selection)"
    if width < 1 or height < 1:
        raise SizeError(f"{what} is empty ({width}×{height}); select some pixels first")
    too_many = width * height > max_pixels
    too_wide = max_side > 0 and max(width, height) > max_side
    if too_many or too_wide:
        limit = f"{max_pixels / 1e6:.1f} megapixels"
        if max_side:
            limit += f" and {max_side} pixels a side"
        raise SizeError(
            f"{what} is {width}×{height} = {width * height / 1e6:.1f} megapixels; DHI works on "
            f"at most {limit}. Select a smaller part with the Rectangle Select tool, or scale "
            "the image down (Image ▸ Scale Image…), then run it again."
        )


# ---- byte-pair lookup tables --------------------------------------------------------------

_LITTLE = sys.byteorder == "little"


def _pair_lut(fn: Callable[[int, int], int]) -> bytes:
    """Table over v = a 16-bit word made of bytes (first, second) in memory order."""
    out = bytearray(65536)
    for hi in range(256):
        base = hi << 8
        for lo in range(256):
            first, second = (lo, hi) if _LITTLE else (hi, lo)
            out[base | lo] = fn(first, second)
    return bytes(out)


@cache
def _lut_on_white() -> bytes:
    # c over white with straight alpha a: c*a/255 + 255*(1 - a/255), rounded.
    return _pair_lut(lambda c, a: 255 - ((255 - c) * a + 127) // 255)


@cache
def _lut_multiply() -> bytes:
    return _pair_lut(lambda a, m: (a * m + 127) // 255)


def _map_pairs(first: bytes, second: bytes, lut: bytes) -> bytes:
    if len(first) != len(second):
        raise ValueError(f"planes differ in length: {len(first)} vs {len(second)}")
    pairs = bytearray(2 * len(first))
    pairs[0::2] = first
    pairs[1::2] = second
    words = array("H")
    words.frombytes(pairs)
    return bytes(map(lut.__getitem__, words))


def deinterleave(data: bytes, channels: int) -> list[bytes]:
    """Planes of a packed buffer: b"RGBARGBA" -> [b"RR", b"GG", b"BB", b"AA"]."""
    if channels < 1 or len(data) % channels:
        raise ValueError(f"{len(data)} bytes is not a whole number of {channels}-channel pixels")
    return [bytes(data[i::channels]) for i in range(channels)]


def interleave(planes: list[bytes]) -> bytes:
    n = len(planes[0])
    if any(len(p) != n for p in planes):
        raise ValueError("planes differ in length")
    out = bytearray(n * len(planes))
    for i, plane in enumerate(planes):
        out[i :: len(planes)] = plane
    return bytes(out)


# ---- the conversions ----------------------------------------------------------------------


def apply_mask(data: bytes, channels: int, mask: bytes) -> bytes:
    """Multiply the last (alpha) channel of packed pixels by a coverage mask (0..255)."""
    planes = deinterleave(data, channels)
    if mask.count(255) == len(mask):  # a rectangular selection: nothing to do
        return bytes(data)
    planes[-1] = _map_pairs(planes[-1], mask, _lut_multiply())
    return interleave(planes)


def composite_on_white(data: bytes, channels: int) -> bytes:
    """Packed straight-alpha pixels (YA or RGBA) -> the same without alpha, over white."""
    if channels not in (2, 4):
        raise ValueError(f"expected 2 (YA) or 4 (RGBA) channels, got {channels}")
    planes = deinterleave(data, channels)
    alpha = planes[-1]
    if alpha.count(255) == len(alpha):  # opaque: the common case for a scanned drawing
        return planes[0] if channels == 2 else interleave(planes[:-1])
    lut = _lut_on_white()
    colour = [_map_pairs(p, alpha, lut) for p in planes[:-1]]
    return colour[0] if len(colour) == 1 else interleave(colour)


_INVERT = bytes(255 - i for i in range(256))


def gray_to_ink(gray: bytes) -> bytes:
    """Grey on white -> packed Y'A: black ink whose alpha is its darkness.

    Laid over white it reproduces the grey exactly; over the drawing it adds only
    the marks, so the source stays visible under the new layer.
    """
    return interleave([bytes(len(gray)), gray.translate(_INVERT)])


def gray_to_ink_rgba(gray: bytes) -> bytes:
    zeros = bytes(len(gray))
    return interleave([zeros, zeros, zeros, gray.translate(_INVERT)])


def rgb_to_rgba(rgb: bytes, alpha: int = 255) -> bytes:
    planes = deinterleave(rgb, 3)
    return interleave([*planes, bytes([alpha]) * len(planes[0])])


def gray_to_gray_alpha(gray: bytes, alpha: int = 255) -> bytes:
    return interleave([gray, bytes([alpha]) * len(gray)])


def ink_fraction(gray: bytes, threshold: int = 128) -> float:
    """Share of pixels darker than `threshold`: how much of a result is ink."""
    if not gray:
        return 0.0
    is_dark = bytes(1 if v < threshold else 0 for v in range(256))
    return gray.translate(is_dark).count(1) / len(gray)


# ---- layers and paths -----------------------------------------------------------------------


def hatch_layer_name(
    azimuth: float, elevation: float, texture: str, variant: str, seed: int
) -> str:
    """ "Hatching (az 135°, el 40°, texture default, DM, seed 0)" """
    tex = texture or "default"
    if len(tex) > 40:  # a folder path: keep its end, which names the set
        tex = "…" + tex[-39:]
    return (
        f"Hatching (az {azimuth:.0f}°, el {elevation:.0f}°, texture {tex}, "
        f"{variant.upper()}, seed {seed})"
    )


def polyline_controlpoints(
    points: list[list[float]] | list[tuple[float, float]], dx: float = 0.0, dy: float = 0.0
) -> tuple[list[float], bool]:
    """A polyline -> GIMP Bézier control points (in-handle, anchor, out-handle per point).

    Straight segments have their handles on the anchor. A polyline whose ends coincide
    becomes a closed stroke without the repeated point. `dx, dy` move it from the
    region's coordinates onto the canvas.
    """
    pts = [(float(p[0]) + dx, float(p[1]) + dy) for p in points]
    closed = len(pts) > 2 and pts[0] == pts[-1]
    if closed:
        pts = pts[:-1]
    out: list[float] = []
    for x, y in pts:
        out += [x, y, x, y, x, y]
    return out, closed


def reorder_channels(data: bytes, channels: int, order: list[int], itemsize: int = 1) -> bytes:
    """Pick and reorder the channels of packed pixels (uint8 or 4-byte float items).

    Works on whole items without decoding them, so float32 masks move at C speed:
    reorder_channels(bgr, 3, [2, 1, 0]) -> rgb.
    """
    code = {1: "B", 4: "I" if array("I").itemsize == 4 else "L"}[itemsize]
    items = array(code)
    items.frombytes(data)
    if len(items) % channels:
        raise ValueError(f"{len(data)} bytes is not a whole number of {channels}-channel pixels")
    n = len(items) // channels
    out = array(code, bytes(n * len(order) * itemsize))
    for i, src in enumerate(order):
        if not 0 <= src < channels:
            raise ValueError(f"channel {src} does not exist in {channels}-channel pixels")
        out[i :: len(order)] = items[src::channels]
    return out.tobytes()


def neutral_rgba_to_gray_alpha(rgba: bytes) -> bytes | None:
    """RGBA whose R = G = B (black ink, grey art) -> packed Y'A; None if it has colour.

    Writing Y'A straight into a grey layer skips babl's slow RGBA -> Y'A u8 conversion.
    """
    r, g, b, a = deinterleave(rgba, 4)
    if r != g or g != b:
        return None
    return interleave([r, a])


# ---- native layer formats: skip babl's slow first-time conversions ---------------------------
#
# babl plans each new format pair on first use, which costs 0.2-1 s in every plug-in
# process (GIMP starts a fresh one per run). Reading a layer in its own format is a
# plain copy; 8- and 16-bit layers are then converted here with lookup tables.

NATIVE_U8 = {"Y' u8": 1, "Y'A u8": 2, "R'G'B' u8": 3, "R'G'B'A u8": 4}
NATIVE_U16 = {
    f"{name} u16": (len(name.replace("'", "")), "'" not in name)
    for name in ("Y", "Y'", "YA", "Y'A", "RGB", "R'G'B'", "RGBA", "R'G'B'A")
}  # encoding -> (channels, colour is linear light)


def srgb_encode(linear: float) -> float:
    """The sRGB transfer curve (IEC 61966-2-1), linear light -> perceptual, both in [0, 1]."""
    if linear <= 0.0031308:
        return 12.92 * linear
    return 1.055 * linear ** (1 / 2.4) - 0.055


def srgb_decode(encoded: float) -> float:
    if encoded <= 0.04045:
        return encoded / 12.92
    return ((encoded + 0.055) / 1.055) ** 2.4


@cache
def _lut_u16_to_u8(linear: bool) -> bytes:
    if linear:
        return bytes(round(255 * srgb_encode(v / 65535)) for v in range(65536))
    return bytes((v + 128) // 257 for v in range(65536))


@cache
def _lut_u8_to_u16(linear: bool) -> array:
    if linear:
        return array("H", (round(65535 * srgb_decode(v / 255)) for v in range(256)))
    return array("H", (257 * v for v in range(256)))


def u16_to_u8(data: bytes, encoding: str) -> tuple[bytes, int]:
    """A native u16 buffer ("RGB u16", "Y'A u16", ...) -> (perceptual u8 bytes, channels)."""
    channels, linear = NATIVE_U16[encoding]
    has_alpha = "A" in encoding.split()[0]
    words = array("H")
    words.frombytes(data)
    planes = []
    for c in range(channels):
        alpha = has_alpha and c == channels - 1  # alpha is coverage: never an sRGB curve
        lut = _lut_u16_to_u8(linear and not alpha)
        planes.append(bytes(map(lut.__getitem__, words[c::channels])))
    return interleave(planes), channels


def u8_to_u16(data: bytes, encoding: str) -> bytes:
    """Perceptual u8 bytes -> the native u16 `encoding` with the same channels."""
    channels, linear = NATIVE_U16[encoding]
    has_alpha = "A" in encoding.split()[0]
    n = len(data) // channels
    out = array("H", bytes(2 * n * channels))
    for c in range(channels):
        alpha = has_alpha and c == channels - 1
        lut = _lut_u8_to_u16(linear and not alpha)
        out[c::channels] = array("H", map(lut.__getitem__, data[c::channels]))
    return out.tobytes()


def gimp_read_plan(encoding: str, gray: bool) -> tuple[str, str]:
    """How to read a layer whose babl encoding is `encoding`: (format to ask GEGL, kind).

    kind "u8": the bytes are ready; "u16": convert with u16_to_u8; "babl": GEGL converts
    (float and half layers; slow on first use in each process).
    """
    if encoding in NATIVE_U8:
        return encoding, "u8"
    if encoding in NATIVE_U16:
        return encoding, "u16"
    return (FORMAT_GRAY_ALPHA if gray else FORMAT_RGBA), "babl"


def gimp_write_plan(encoding: str, rgba: bytes) -> tuple[str, bytes]:
    """Our R'G'B'A u8 result -> (format, bytes) cheapest to write into a layer of `encoding`."""
    if encoding == "R'G'B'A u8":
        return encoding, rgba
    if encoding == "Y'A u8":
        ya = neutral_rgba_to_gray_alpha(rgba)
        if ya is not None:
            return encoding, ya
    if encoding in NATIVE_U16:
        channels, _ = NATIVE_U16[encoding]
        if channels == 4:
            return encoding, u8_to_u16(rgba, encoding)
        ya = neutral_rgba_to_gray_alpha(rgba)
        if channels == 2 and ya is not None:
            return encoding, u8_to_u16(ya, encoding)
    return FORMAT_RGBA, rgba
