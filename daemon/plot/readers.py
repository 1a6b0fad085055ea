"""Readers: the vectoriser's graph JSON, stroke-document JSON, SVG and G-code -> Document.

The format is found from the content, not the file name, so a mislabelled file still reads and
a file that is none of these gets one clear error.
"""

from __future__ import annotations

import io
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from daemon.plot.document import CSS_PX_MM, MM_PER_INCH, Document, DocumentError, Layer
from daemon.plot.strokes import GraphError, graph_to_strokes

MAX_INPUT_BYTES = 64 * 1024 * 1024
FORMATS = ("graph JSON", "stroke JSON", "SVG", "G-code")


def read_path(path: str | Path, tolerance: float = 0.05) -> Document:
    p = Path(path)
    if not p.exists():
        raise DocumentError(f"{p}: no such file")
    if p.is_dir():
        raise DocumentError(f"{p} is a folder; give a graph JSON, SVG or G-code file")
    size = p.stat().st_size
    if size > MAX_INPUT_BYTES:
        raise DocumentError(
            f"{p} is {size / 1e6:.0f} MB; the limit is {MAX_INPUT_BYTES // 10**6} MB"
        )
    return read_bytes(p.read_bytes(), name=str(p), tolerance=tolerance)


def read_bytes(data: bytes, name: str = "input", tolerance: float = 0.05) -> Document:
    """Detect the format of ``data`` and read it (``tolerance``: curve flattening, mm)."""
    head = data[:4096].lstrip(b"\xef\xbb\xbf \t\r\n")
    if head.startswith(b"{"):
        try:
            obj = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DocumentError(f"{name}: looks like JSON but does not parse: {exc}") from None
        return read_json(obj, name)
    if head.startswith(b"<") and (b"<svg" in data[:65536] or b"<SVG" in data[:65536]):
        return read_svg(data, name, tolerance)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = ""
    if text and _looks_like_gcode(text):
        return read_gcode(text, name, tolerance)
    raise DocumentError(
        f"{name} is not a drawing DHI can read: expected an SVG, G-code or the vectoriser's "
        'graph JSON ({"width", "height", "vertices", "edges", "strokes"})'
    )


# ---- JSON: the vectoriser's graph, or a stroke document ----------------------------------


def read_json(obj: Any, name: str = "input") -> Document:
    """Read a graph JSON (pixels) or a stroke document JSON (``"layers"``, in mm or px)."""
    if not isinstance(obj, dict):
        raise DocumentError(f"{name}: the JSON must be an object, got {type(obj).__name__}")
    if "layers" in obj:
        return _read_stroke_document(obj, name)
    if "vertices" in obj or "strokes" in obj:
        return _read_graph(obj, name)
    raise DocumentError(
        f'{name}: JSON without "vertices"/"edges"/"strokes" or "layers"; expected the '
        'vectoriser\'s graph {"width", "height", "vertices", "edges", "strokes"}'
    )


def _number(obj: dict, key: str, name: str, default: float | None = None) -> float:
    value = obj.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise DocumentError(f'{name}: "{key}" must be a finite number, got {value!r}')
    if value <= 0:
        raise DocumentError(f'{name}: "{key}" must be positive, got {value}')
    return float(value)


def _points(value: Any, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DocumentError(f"{what} must be a list of [x, y] numbers") from None
    if arr.size == 0:
        return arr.reshape(0, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise DocumentError(f"{what} must be a list of [x, y] pairs; got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        row = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise DocumentError(f"{what} point {row} has a NaN or infinite coordinate")
    return arr


def _read_graph(obj: dict, name: str) -> Document:
    width = _number(obj, "width", name)
    height = _number(obj, "height", name)
    verts = _points(obj.get("vertices", []), f"{name}: vertices")
    strokes_in = obj.get("strokes") or []
    if not isinstance(strokes_in, list):
        raise DocumentError(f'{name}: "strokes" must be a list')
    strokes: list[np.ndarray] = []
    for i, s in enumerate(strokes_in):
        if not isinstance(s, list):
            raise DocumentError(f"{name}: stroke {i} must be a list")
        if s and all(isinstance(v, int) and not isinstance(v, bool) for v in s):
            idx = np.asarray(s, dtype=np.int64)
            if idx.min() < 0 or idx.max() >= len(verts):
                raise DocumentError(
                    f"{name}: stroke {i} refers to a vertex outside 0..{len(verts) - 1}"
                )
            strokes.append(verts[idx])
        else:
            strokes.append(_points(s, f"{name}: stroke {i}"))
    if not strokes and obj.get("edges"):
        try:
            strokes = graph_to_strokes(verts, obj["edges"])
        except GraphError as exc:
            raise DocumentError(f"{name}: {exc}") from None
    # Pixels have no physical size: placement fits the page into the machine's box.
    px = CSS_PX_MM
    doc = Document.from_strokes(
        [s * px for s in strokes], width * px, height * px, physical=False, source=name
    )
    return doc


def _read_stroke_document(obj: dict, name: str) -> Document:
    units = obj.get("units", "mm")
    scale = {"mm": 1.0, "px": CSS_PX_MM, "in": MM_PER_INCH, "cm": 10.0}.get(units)
    if scale is None:
        raise DocumentError(f'{name}: "units" must be one of mm, cm, in, px; got {units!r}')
    width = _number(obj, "width", name)
    height = _number(obj, "height", name)
    layers_in = obj["layers"]
    if not isinstance(layers_in, list):
        raise DocumentError(f'{name}: "layers" must be a list of {{"name", "strokes"}}')
    layers = []
    for li, ly in enumerate(layers_in):
        if not isinstance(ly, dict) or not isinstance(ly.get("strokes", []), list):
            raise DocumentError(f'{name}: layer {li} must be {{"name": ..., "strokes": [...]}}')
        strokes = [
            _points(s, f"{name}: layer {li} stroke {si}") * scale
            for si, s in enumerate(ly.get("strokes", []))
        ]
        doc_layer = Document.from_strokes(strokes, 1, 1, layer=str(ly.get("name", li + 1)))
        layers.append(Layer(doc_layer.layers[0].name, doc_layer.layers[0].strokes))
    physical = units != "px" and obj.get("physical", True) is not False
    return Document(layers, width * scale, height * scale, physical=physical, source=name)


def document_to_json(doc: Document) -> dict[str, Any]:
    """The stroke-document JSON that :func:`read_json` reads back (mm)."""
    return {
        "units": "mm",
        "width": doc.width,
        "height": doc.height,
        "physical": doc.physical,
        "layers": [
            {"name": ly.name, "strokes": [np.round(s, 4).tolist() for s in ly.strokes]}
            for ly in doc.layers
        ],
    }


# ---- SVG -----------------------------------------------------------------------------------


def _flatten(seg: Any, tol_px: float, depth: int = 0, t0: float = 0.0, t1: float = 1.0) -> list:
    """Adaptive subdivision of a curve segment until the chord is within ``tol_px``."""
    a, b = seg.point(t0), seg.point(t1)
    tm = (t0 + t1) / 2
    m = seg.point(tm)
    # Deviation of the midpoint and quarter points from the chord (quarters catch S-curves).
    q1, q3 = seg.point((t0 + tm) / 2), seg.point((tm + t1) / 2)
    ax, ay, bx, by = a.x, a.y, b.x, b.y
    dx, dy = bx - ax, by - ay
    norm = math.hypot(dx, dy)

    def dev(p: Any) -> float:
        if norm < 1e-12:
            return math.hypot(p.x - ax, p.y - ay)
        return abs((p.x - ax) * dy - (p.y - ay) * dx) / norm

    if depth >= 16 or max(dev(m), dev(q1), dev(q3)) <= tol_px:
        return [(bx, by)]
    return _flatten(seg, tol_px, depth + 1, t0, tm) + _flatten(seg, tol_px, depth + 1, tm, t1)


def read_svg(data: bytes, name: str = "input", tolerance: float = 0.05) -> Document:
    import svgelements as se

    try:
        svg = se.SVG.parse(io.BytesIO(data), reify=True, ppi=96.0)
    except Exception as exc:  # noqa: BLE001 - svgelements raises many types on bad XML
        raise DocumentError(f"{name}: not a valid SVG ({type(exc).__name__}: {exc})") from None
    tol_px = max(tolerance, 1e-4) / CSS_PX_MM
    layers: list[Layer] = []
    loose: list[np.ndarray] = []

    def shapes_of(node: Any) -> list[np.ndarray]:
        out: list[np.ndarray] = []
        elements = node.select() if isinstance(node, se.Group) else [node]
        for el in elements:
            if not isinstance(el, se.Shape):
                continue
            if el.values.get("visibility") == "hidden" or el.values.get("display") == "none":
                continue
            out.extend(_shape_polylines(se, el, tol_px))
        return out

    for child in svg:
        if isinstance(child, se.Group):
            strokes = shapes_of(child)
            if strokes:
                label = child.values.get("{http://www.inkscape.org/namespaces/inkscape}label")
                layers.append(Layer(str(label or child.id or len(layers) + 1), strokes))
        elif isinstance(child, se.Shape):
            loose.extend(shapes_of(child))
    if loose:
        layers.insert(0, Layer("1", loose))
    for ly in layers:
        ly.strokes = [s * CSS_PX_MM for s in ly.strokes]
    width = float(svg.width or 0) * CSS_PX_MM
    height = float(svg.height or 0) * CSS_PX_MM
    doc = Document(layers, width, height, physical=True, source=name)
    if (width <= 0 or height <= 0) and not doc.is_empty:
        _, _, xmax, ymax = doc.bounds()
        doc.width, doc.height = max(width, xmax), max(height, ymax)
    return doc


def _shape_polylines(se: Any, el: Any, tol_px: float) -> list[np.ndarray]:
    path = se.Path(el) if not isinstance(el, se.Path) else el
    out: list[np.ndarray] = []
    cur: list[tuple[float, float]] = []
    for seg in path:
        if isinstance(seg, se.Move):
            if len(cur) >= 2:
                out.append(np.asarray(cur))
            cur = [(seg.end.x, seg.end.y)]
        elif isinstance(seg, se.Close):
            if cur and seg.end is not None:
                cur.append((seg.end.x, seg.end.y))
        elif isinstance(seg, se.Line):
            if not cur:
                cur = [(seg.start.x, seg.start.y)]
            cur.append((seg.end.x, seg.end.y))
        else:  # curves and arcs
            if not cur:
                cur = [(seg.start.x, seg.start.y)]
            cur.extend(_flatten(seg, tol_px))
    if len(cur) >= 2:
        out.append(np.asarray(cur))
    return out


# ---- G-code --------------------------------------------------------------------------------

_WORD = re.compile(r"([A-Z])\s*([-+]?(?:\d+\.?\d*|\.\d+))")
_COMMENT = re.compile(r"\([^)]*\)|;.*$")


def _looks_like_gcode(text: str) -> bool:
    seen = 0
    for raw in text.splitlines()[:200]:
        line = _COMMENT.sub("", raw.upper()).strip()
        if not line or line == "%":
            continue
        if re.fullmatch(r"(?:N\d+\s*)?(?:[A-Z]\s*[-+]?(?:\d+\.?\d*|\.\d+)\s*)+", line):
            seen += 1
        elif not line.startswith("$"):
            return False
    return seen > 0


def read_gcode(text: str, name: str = "input", tolerance: float = 0.05) -> Document:
    """G1/G2/G3 moves are drawn, G0 moves travel; G20/G21 and G90/G91 are honoured.

    The machine's y-up coordinates become page coordinates flipped about the drawing's top.
    """
    unit = 1.0
    absolute = True
    motion = 0
    x = y = 0.0
    strokes: list[list[tuple[float, float]]] = []
    cur: list[tuple[float, float]] = []
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = _COMMENT.sub("", raw.upper()).strip()
        if not line or line.startswith("$") or line == "%":
            continue
        words = _WORD.findall(line)
        if not words:
            raise DocumentError(f"{name}: line {lineno} is not G-code: {raw.strip()[:60]!r}")
        vals: dict[str, float] = {}
        for letter, num in words:
            value = float(num)
            if letter == "G":
                g = round(value, 1)
                if g in (0, 1, 2, 3):
                    motion = int(g)
                elif g == 20:
                    unit = MM_PER_INCH
                elif g == 21:
                    unit = 1.0
                elif g == 90:
                    absolute = True
                elif g == 91:
                    absolute = False
            else:
                vals[letter] = value
        if "X" not in vals and "Y" not in vals:
            continue
        nx = vals.get("X", x / unit if absolute else 0.0) * unit
        ny = vals.get("Y", y / unit if absolute else 0.0) * unit
        if not absolute:
            nx, ny = x + nx, y + ny
        if not (math.isfinite(nx) and math.isfinite(ny)):
            raise DocumentError(f"{name}: line {lineno} has a non-finite coordinate")
        if motion == 0:
            if len(cur) >= 2:
                strokes.append(cur)
            cur = [(nx, ny)]
        else:
            if not cur:
                cur = [(x, y)]
            if motion in (2, 3) and ("I" in vals or "J" in vals):
                cx, cy = x + vals.get("I", 0.0) * unit, y + vals.get("J", 0.0) * unit
                cur.extend(_arc_points(x, y, nx, ny, cx, cy, motion == 2, tolerance))
            else:
                cur.append((nx, ny))
        x, y = nx, ny
    if len(cur) >= 2:
        strokes.append(cur)
    if not strokes:
        return Document([Layer("1", [])], 1.0, 1.0, physical=True, source=name)
    arrays = [np.asarray(s, dtype=np.float64) for s in strokes]
    pts = np.concatenate(arrays)
    top = max(float(pts[:, 1].max()), 0.0)
    right = max(float(pts[:, 0].max()), 0.0)
    flipped = [np.column_stack([a[:, 0], top - a[:, 1]]) for a in arrays]
    return Document.from_strokes(flipped, max(right, 1e-3), max(top, 1e-3), True, source=name)


def _arc_points(
    x0: float, y0: float, x1: float, y1: float, cx: float, cy: float, cw: bool, tol: float
) -> list[tuple[float, float]]:
    r = math.hypot(x0 - cx, y0 - cy)
    a0, a1 = math.atan2(y0 - cy, x0 - cx), math.atan2(y1 - cy, x1 - cx)
    sweep = a1 - a0
    if cw and sweep >= 0:
        sweep -= 2 * math.pi
    elif not cw and sweep <= 0:
        sweep += 2 * math.pi
    step = 2 * math.acos(max(-1.0, min(1.0, 1 - tol / r))) if r > tol else math.pi / 4
    n = max(2, math.ceil(abs(sweep) / max(step, 1e-3)))
    ts = np.linspace(0, 1, n + 1)[1:]
    pts = [(cx + r * math.cos(a0 + sweep * t), cy + r * math.sin(a0 + sweep * t)) for t in ts]
    pts[-1] = (x1, y1)
    return pts
