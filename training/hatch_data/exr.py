"""A reader for the uncompressed scanline OpenEXR files Blender's File Output node writes.

Only what `blender_scripts/scene.py` asks Blender for: scanline images, compression NONE,
half or float channels. Anything else gets a clear error rather than wrong pixels.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

_MAGIC = 20000630
_TYPES = {1: np.dtype("<f2"), 2: np.dtype("<f4"), 0: np.dtype("<u4")}


class ExrError(ValueError):
    pass


def _cstr(buf: bytes, pos: int) -> tuple[str, int]:
    end = buf.index(b"\0", pos)
    return buf[pos:end].decode("latin-1"), end + 1


def read_exr(path: str | Path) -> dict[str, np.ndarray]:
    """{channel name: H x W float32} for an uncompressed scanline EXR."""
    path = Path(path)
    buf = path.read_bytes()
    if len(buf) < 8 or struct.unpack_from("<i", buf, 0)[0] != _MAGIC:
        raise ExrError(f"{path}: not an OpenEXR file")
    version = struct.unpack_from("<i", buf, 4)[0]
    if version & 0x200 or version & 0x1000:
        raise ExrError(f"{path}: tiled or multi-part EXR is not supported")
    pos = 8
    attrs: dict[str, tuple[str, bytes]] = {}
    while True:
        name, pos = _cstr(buf, pos)
        if not name:
            break
        typ, pos = _cstr(buf, pos)
        size = struct.unpack_from("<i", buf, pos)[0]
        pos += 4
        attrs[name] = (typ, buf[pos : pos + size])
        pos += size
    if attrs.get("compression", ("", b"\1"))[1][0] != 0:
        raise ExrError(f"{path}: compressed EXR; set the File Output codec to NONE")
    xmin, ymin, xmax, ymax = struct.unpack("<4i", attrs["dataWindow"][1])
    width, height = xmax - xmin + 1, ymax - ymin + 1
    chans: list[tuple[str, np.dtype]] = []
    raw, cpos = attrs["channels"][1], 0
    while raw[cpos] != 0:
        cname, cpos = _cstr(raw, cpos)
        ptype = struct.unpack_from("<i", raw, cpos)[0]
        cpos += 16
        chans.append((cname, _TYPES[ptype]))
    offsets = np.frombuffer(buf, "<u8", count=height, offset=pos)
    row = np.dtype([("y", "<i4"), ("n", "<i4")] + [(c, dt, (width,)) for c, dt in chans])
    start = int(offsets[0])
    if np.any(np.diff(offsets.astype(np.int64)) != row.itemsize):
        raise ExrError(f"{path}: scanlines are not stored contiguously in order")
    rows = np.frombuffer(buf, row, count=height, offset=start)
    order = np.argsort(rows["y"])
    return {c: rows[c][order].astype(np.float32) for c, _ in chans}
