"""Hershey single-stroke fonts (PyPI `Hershey-Fonts`) as line-drawing source.

Only single-stroke faces are used: duplex and triplex faces trace each line
twice, which would teach the net that a double line is one edge. The package's
`cyrillic` (and `cyrilc_1`) faces are complex ones too (their "O" is three
strokes, an outline and two inner arcs), so they are left out; no single-stroke
Cyrillic face ships with it. Single-stroke faces still have a few glyphs drawn twice over
(every face's brackets, braces and tilde; the script face's digits and most of its
punctuation): a glyph that runs over more than half its own length twice is left out too.
A sample is a short run of 1-4 glyphs of one font, so glyphs touch and cross
like letters in handwriting; every glyph in it comes from the sample's split.
"""

from __future__ import annotations

from functools import cache

import numpy as np

from training.lines.labels import arc_length
from training.lines.splits import check_split, split_of

FONTS = ("futural", "rowmans", "scripts", "greek")
DOUBLE_GAP = 1.2  # font units (a capital is about 21 high)
MAX_DOUBLED = 0.5


@cache
def _font_glyphs(font: str) -> dict[str, list[np.ndarray]]:
    from HersheyFonts import HersheyFonts

    h = HersheyFonts()
    h.load_default_font(font)
    glyphs: dict[str, list[np.ndarray]] = {}
    for char, glyph in h.all_glyphs.items():
        strokes = [np.asarray(s, dtype=np.float32) for s in glyph.strokes if len(s) >= 2]
        if strokes and doubled_share(strokes) <= MAX_DOUBLED:
            # Hershey y grows downwards already (the cap line is negative), as image rows do.
            glyphs[char] = strokes
    return glyphs


def doubled_share(strokes: list[np.ndarray], step: float = 0.25) -> float:
    """The share of a glyph's length that another part of it runs over (within
    ``DOUBLE_GAP`` font units): another stroke, or the same stroke further along it."""
    from scipy.spatial import cKDTree

    pts, stroke, arc = [], [], []
    for k, s in enumerate(strokes):
        s = np.asarray(s, np.float64)
        along = arc_length(s)
        t = np.linspace(0.0, along[-1], max(2, int(np.ceil(along[-1] / step)) + 1))
        pts.append(np.stack([np.interp(t, along, s[:, 0]), np.interp(t, along, s[:, 1])], 1))
        stroke.append(np.full(len(t), k))
        arc.append(t)
    p, sid, pos = np.concatenate(pts), np.concatenate(stroke), np.concatenate(arc)
    pairs = cKDTree(p).query_pairs(DOUBLE_GAP, output_type="ndarray")
    if not len(pairs):
        return 0.0
    i, j = pairs.T
    # Points of one stroke within a few units of each other along it are neighbours, not a
    # second pass; a sharp corner's arms are only near each other close to the corner.
    over = (sid[i] != sid[j]) | (np.abs(pos[i] - pos[j]) > 4.0)
    doubled = np.zeros(len(p), bool)
    doubled[i[over]] = doubled[j[over]] = True
    return float(doubled.mean())


@cache
def glyph_ids(split: str) -> tuple[str, ...]:
    """All `font/U+XXXX` glyph ids in a split, in a fixed order."""
    check_split(split)
    ids = []
    for font in FONTS:
        for char in sorted(_font_glyphs(font)):
            gid = f"{font}/U+{ord(char):04X}"
            if split_of(f"hershey:{gid}") == split:
                ids.append(gid)
    return tuple(ids)


def glyph_strokes(gid: str) -> list[np.ndarray]:
    font, code = gid.split("/U+")
    return [s.copy() for s in _font_glyphs(font)[chr(int(code, 16))]]


def drawing(split: str, rng: np.random.Generator) -> tuple[list[np.ndarray], str]:
    """Strokes of a 1-4 glyph run from `split`, and an id naming the glyphs."""
    ids = glyph_ids(split)
    if not ids:
        raise ValueError(f"the hershey source has no glyphs in split {split!r}")
    n = int(rng.integers(1, 5))
    font = FONTS[int(rng.integers(len(FONTS)))]
    font_pool = [g for g in ids if g.startswith(font + "/")] or list(ids)
    chosen = [font_pool[int(rng.integers(len(font_pool)))] for _ in range(n)]
    per_row = 2 if n > 2 else n
    strokes: list[np.ndarray] = []
    x = 0.0
    y = 0.0
    for i, gid in enumerate(chosen):
        if i and i % per_row == 0:
            x, y = 0.0, y + 26.0 * float(rng.uniform(0.8, 1.0))
        glyph = glyph_strokes(gid)
        pts = np.concatenate(glyph)
        x0, x1 = float(pts[:, 0].min()), float(pts[:, 0].max())
        # Tight or overlapping spacing makes neighbouring glyphs touch and cross.
        shift = x - x0
        for s in glyph:
            strokes.append(s + np.array([shift, y], dtype=np.float32))
        x += (x1 - x0) + float(rng.uniform(-3.0, 4.0))
    return strokes, "|".join(chosen)
