"""Levelling uneven paper: a sketch photographed under a lamp, or a scan with a shadow.

A drawing on paper is ``lighting × reflectance``. DHI's binarisation and both nets assume
the paper is one grey level (with grain); a lamp's fall-off or a phone's vignetting makes
one side of the page darker than light ink on the other, and a global threshold then takes
the dark side for ink (on held-out drawings at a 4-px pen, a lamp's fall-off to 70 % of the
light cut the vectoriser's vertex F1 from 0.75 to 0.10; benchmarks/bench_scans.py). So the
lighting is estimated and divided out:

1. At about 128 px on the short side, a grey dilation (max filter) over 1/14 of the page
   wipes out the lines, which are thinner than that, and leaves the paper's brightness.
2. A dense patch of ink larger than the window (a scribbled fill) survives the dilation as
   a dark hole. A robust cubic surface fitted to the dilated paper (points far below it are
   dropped and the fit repeated) says what the paper there would be, and replaces it.
3. The field, blurred and scaled back up, divides the image, and the brightest paper keeps
   its level.

Paper that is even to within ``UNEVEN_LEVELS`` grey levels is left exactly as it is, so a
clean scan gives the same result as before, unless it is dim: paper under ``PAPER_FLOOR``
is brought up to ``PAPER_TARGET`` (a gain, levelled or not). A page with no bright paper
(a dark page, light ink to be inverted) is left alone: its own checks speak for it.
"""

from __future__ import annotations

import cv2
import numpy as np

WORK_SIDE = 128  # px on the short side: lighting varies over the page, not over a line
WINDOW_FRACTION = 1 / 14  # of the short side: wider than any line, narrower than a shadow
UNEVEN_LEVELS = 12.0  # grey levels of spread in the paper before it is levelled
MIN_PAPER = 96.0  # a field darker than this at its brightest is no lit paper
PAPER_SHARE_RATIO = 0.85  # the page's median over the field: paper is most of a drawing
FIT_DEGREE = 3
FIT_ROUNDS = 4
HOLE_RATIO = 0.6  # dilated paper this far below the surface is a patch of ink, not shade
# Paper darker than PAPER_FLOOR at its brightest (a page photographed in dim light, or dimmed
# all over by a lamp off the page) is brought up to PAPER_TARGET: both nets learnt paper of
# 209-255 grey levels, and the segmenter took a levelled page whose paper stayed at 165 for
# ink from edge to edge (session 15; 2 of 72 lit validation pages, 80 % of that look's errors).
PAPER_FLOOR = 200.0
PAPER_TARGET = 232.0


def _powers(t: np.ndarray) -> np.ndarray:
    """(n, FIT_DEGREE + 1): 1, t, t², … of coordinates scaled to [-1, 1]."""
    return t[:, None] ** np.arange(FIT_DEGREE + 1)[None, :]


def _robust_surface(values: np.ndarray) -> np.ndarray:
    """A smooth surface under the paper: a least-squares cubic in x and y, refitted without
    the points well below it (ink holes sit below the paper; glare above it stays in)."""
    h, w = values.shape
    px, py = _powers(np.linspace(-1, 1, w)), _powers(np.linspace(-1, 1, h))
    terms = [(i, j) for i in range(FIT_DEGREE + 1) for j in range(FIT_DEGREE + 1 - i)]
    # A cubic needs no 16k points: fit on a regular sample of about 1k.
    step = max(1, int(np.sqrt(h * w / 1024)))
    rows, cols = np.arange(0, h, step), np.arange(0, w, step)
    a = np.stack([np.outer(py[rows, j], px[cols, i]).ravel() for i, j in terms], 1)
    v = values[np.ix_(rows, cols)].ravel().astype(np.float64)
    keep = np.ones(len(v), bool)
    coef = np.zeros(len(terms))
    for _ in range(FIT_ROUNDS):
        coef, *_ = np.linalg.lstsq(a[keep], v[keep], rcond=None)
        resid = v - a @ coef
        spread = 1.4826 * float(np.median(np.abs(resid[keep]))) + 1e-6
        new_keep = resid > -max(3.0 * spread, 4.0)
        if new_keep.sum() < 4 * len(terms) or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    c = np.zeros((FIT_DEGREE + 1, FIT_DEGREE + 1))
    for (i, j), k in zip(terms, coef, strict=True):
        c[j, i] = k
    return py @ c @ px.T  # separable: sum of coef · y^j · x^i over the grid


def _lit_unevenly(values: np.ndarray) -> tuple[bool, float, float]:
    """Whether a paper estimate is bright enough to be paper and uneven enough to level,
    with its level (98th percentile) and spread (98th - 2nd)."""
    lo, hi = (float(v) for v in np.percentile(values, [2, 98]))
    return hi >= MIN_PAPER and hi - lo > UNEVEN_LEVELS, hi, hi - lo


def _dilated_paper(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Step 1 at the working scale: the page, and the paper's brightness with the lines
    wiped out."""
    h, w = gray.shape
    k = max(1.0, min(h, w) / WORK_SIDE)
    sw, sh = max(1, round(w / k)), max(1, round(h / k))
    small = cv2.resize(gray, (sw, sh), interpolation=cv2.INTER_AREA).astype(np.float32)
    side = max(3, int(round(min(sw, sh) * WINDOW_FRACTION)) | 1)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (side, side))
    return small, cv2.dilate(small, kernel), side


def _small_field(dilated: np.ndarray, side: int) -> np.ndarray:
    """Steps 2-3 at the working scale."""
    # Where the dilation still sees ink (a patch wider than the window), trust the surface.
    surface = _robust_surface(dilated)
    field = np.where(dilated < HOLE_RATIO * surface, surface, dilated).astype(np.float32)
    return cv2.GaussianBlur(field, (0, 0), side / 2)


def level_paper(gray: np.ndarray) -> tuple[np.ndarray, float]:
    """``gray`` with uneven lighting divided out, and how uneven the paper was (the spread
    of its brightness in grey levels). Even paper comes back as the same array, with 0."""
    if gray.ndim != 2 or min(gray.shape) < 8:
        return gray, 0.0
    page, dilated, side = _dilated_paper(gray)
    uneven, hi, _ = _lit_unevenly(dilated)
    if not uneven:  # even paper (ink patches only widen this spread)
        return _brighten(gray, hi), 0.0
    small = _small_field(dilated, side)
    uneven, hi, spread = _lit_unevenly(small)
    if not uneven:
        return _brighten(gray, hi), 0.0
    # Most of a drawing is paper, as bright as the field; on a dark page with light lines
    # the dilation finds the lines instead, and most of the page lies far below it.
    if float(np.median(page / np.maximum(small, 1.0))) < PAPER_SHARE_RATIO:
        return gray, 0.0
    h, w = gray.shape
    field = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    level = hi if hi >= PAPER_FLOOR else PAPER_TARGET
    out = gray.astype(np.float32) * (level / np.maximum(field, 1.0))
    return np.clip(out + 0.5, 0, 255).astype(np.uint8), spread


def _brighten(gray: np.ndarray, paper: float) -> np.ndarray:
    """Even paper as it is, or, when it is dim (``paper`` under PAPER_FLOOR, but paper: at
    least MIN_PAPER), scaled up to PAPER_TARGET."""
    if not MIN_PAPER <= paper < PAPER_FLOOR:
        return gray
    out = gray.astype(np.float32) * (PAPER_TARGET / paper)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def uneven_paper_warning(spread: float) -> str:
    return (
        f"the paper's lighting was uneven (its brightness varied by {spread:.0f} grey "
        "levels), so DHI evened it out first; a flat scan or even light gives cleaner lines"
    )
