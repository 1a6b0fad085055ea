"""SVG writer: one <path> per stroke, sized in mm so that one user unit is one millimetre.

The Dobot Magician's software (the seed's arm) draws each <path> as one stroke; vpype and
Inkscape read the same file, with layers as Inkscape layer groups.
"""

from __future__ import annotations

from xml.sax.saxutils import quoteattr

from daemon.plot.document import Document
from daemon.plot.profiles import Profile

WRAP = 80


def _path_data(points, fmt) -> list[str]:
    words = [f"M{fmt(points[0][0])},{fmt(points[0][1])}"]
    words += [f"L{fmt(x)},{fmt(y)}" for x, y in points[1:]]
    lines, cur = [], ""
    for w in words:
        if cur and len(cur) + 1 + len(w) > WRAP - 13:  # room for `<path d="` and `"/>`
            lines.append(cur)
            cur = w
        else:
            cur = f"{cur} {w}" if cur else w
    lines.append(cur)
    return lines


def write_svg(placed: Document, profile: Profile) -> str:
    """SVG text for a placed (box-coordinate, y-down) document; lines are at most 80 chars."""
    w, h = profile.box
    f = profile.fmt
    stroke = profile.svg.get("stroke", "black")
    width = profile.svg.get("stroke_width", 0.3)
    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        '<svg xmlns="http://www.w3.org/2000/svg"',
        '     xmlns:inkscape="http://www.inkscape.org/namespaces/inkscape"',
        f'     width="{f(w)}mm" height="{f(h)}mm" viewBox="0 0 {f(w)} {f(h)}">',
        f"<!-- DHI, profile {profile.name}: 1 user unit = 1 mm -->",
    ]
    for i, layer in enumerate(placed.layers, 1):
        out.append(f'<g id="layer{i}" inkscape:groupmode="layer"')
        out.append(f"   inkscape:label={quoteattr(layer.name[:60])}")
        out.append(f'   fill="none" stroke={quoteattr(str(stroke)[:40])} stroke-width="{width}"')
        out.append('   stroke-linecap="round" stroke-linejoin="round">')
        for s in layer.strokes:
            d = _path_data(s, f)
            if len(d) == 1:
                out.append(f'<path d="{d[0]}"/>')
            else:
                out.append(f'<path d="{d[0]}')
                out.extend(f"  {ln}" for ln in d[1:-1])
                out.append(f'  {d[-1]}"/>')
        out.append("</g>")
    out.append("</svg>")
    return "\n".join(out) + "\n"
