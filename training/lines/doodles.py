"""A seedable procedural doodle generator with Quick, Draw!-like statistics.

Quick, Draw! sketches have 1-20 strokes, mostly short open polylines, some
closed shapes and arcs, drawn with a wobbly hand; strokes often start or end
near an earlier stroke, overshooting it or stopping just short. Each doodle is
a pure function of its id, so doodle ids partition cleanly into splits.
"""

from __future__ import annotations

import numpy as np

from training.lines.splits import check_split, stable_seed

# Doodle coordinates live in a unit box; normalise() fits them to the canvas.


def _jitter(pts: np.ndarray, rng: np.random.Generator, amount: float) -> np.ndarray:
    """Low-frequency hand wobble: a smoothed random walk added along the stroke."""
    if amount <= 0 or len(pts) < 3:
        return pts
    noise = rng.normal(0.0, amount, size=pts.shape)
    kernel = np.ones(5) / 5.0
    smooth = np.stack([np.convolve(noise[:, k], kernel, mode="same") for k in range(2)], axis=1)
    return pts + smooth


def _densify(pts: np.ndarray, step: float) -> np.ndarray:
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        t = np.linspace(0.0, 1.0, n + 1)[1:, None]
        out.append(a + (b - a) * t)
    return np.concatenate(out)


def _polyline(rng: np.random.Generator, start: np.ndarray) -> np.ndarray:
    n = int(rng.integers(2, 7))
    pts = [start]
    heading = rng.uniform(0, 2 * np.pi)
    for _ in range(n - 1):
        heading += rng.normal(0.0, 1.2)
        length = rng.uniform(0.08, 0.45)
        pts.append(pts[-1] + length * np.array([np.cos(heading), np.sin(heading)]))
    return np.array(pts)


def _closed_polygon(rng: np.random.Generator, centre: np.ndarray) -> np.ndarray:
    n = int(rng.integers(3, 7))
    radius = rng.uniform(0.1, 0.35)
    angles = np.sort(rng.uniform(0, 2 * np.pi, n))
    pts = centre + radius * rng.uniform(0.7, 1.2, (n, 1)) * np.stack(
        [np.cos(angles), np.sin(angles)], axis=1
    )
    return np.concatenate([pts, pts[:1]])


def _arc(rng: np.random.Generator, centre: np.ndarray) -> np.ndarray:
    radius = rng.uniform(0.05, 0.35)
    aspect = rng.uniform(0.5, 1.0)
    start = rng.uniform(0, 2 * np.pi)
    closed = rng.random() < 0.4
    sweep = 2 * np.pi * rng.uniform(1.0, 1.08) if closed else rng.uniform(0.5, 1.6) * np.pi
    t = np.linspace(start, start + sweep, max(8, int(40 * sweep / np.pi)))
    rot = rng.uniform(0, np.pi)
    xy = np.stack([radius * np.cos(t), radius * aspect * np.sin(t)], axis=1)
    c, s = np.cos(rot), np.sin(rot)
    return centre + xy @ np.array([[c, -s], [s, c]])


def _scribble(rng: np.random.Generator, start: np.ndarray) -> np.ndarray:
    n = int(rng.integers(15, 60))
    heading = rng.uniform(0, 2 * np.pi)
    turn = rng.normal(0.0, 0.3)
    pts = [start]
    for _ in range(n):
        turn = 0.8 * turn + rng.normal(0.0, 0.35)
        heading += turn
        pts.append(pts[-1] + 0.025 * np.array([np.cos(heading), np.sin(heading)]))
    return np.array(pts)


def _zigzag(rng: np.random.Generator, start: np.ndarray) -> np.ndarray:
    n = int(rng.integers(3, 8))
    heading = rng.uniform(0, 2 * np.pi)
    along = np.array([np.cos(heading), np.sin(heading)])
    across = np.array([-along[1], along[0]])
    step = rng.uniform(0.04, 0.1)
    amp = rng.uniform(0.04, 0.12)
    return np.array(
        [start + i * step * along + (amp if i % 2 else -amp) * across for i in range(n)]
    )


def _attach(rng: np.random.Generator, stroke: np.ndarray, previous: list[np.ndarray]) -> np.ndarray:
    """Make a stroke start on an earlier stroke, overshooting it or stopping short (join noise)."""
    if not previous or rng.random() < 0.4:
        return stroke
    target_stroke = previous[int(rng.integers(len(previous)))]
    target = target_stroke[int(rng.integers(len(target_stroke)))]
    stroke = stroke - stroke[0] + target
    direction = stroke[1] - stroke[0]
    norm = np.linalg.norm(direction)
    if norm > 1e-9:
        # Negative offset overshoots back across the target; positive leaves a small gap.
        offset = rng.choice([-1.0, 1.0]) * rng.uniform(0.005, 0.03)
        stroke = stroke + direction / norm * offset
    return stroke


def drawing(split: str, index: int) -> tuple[list[np.ndarray], str]:
    """The doodle `index` of `split`: its strokes in the unit box, and its id."""
    check_split(split)
    did = f"doodle/{split}/{index}"
    rng = np.random.default_rng(stable_seed("doodle", split, index))
    n_strokes = int(np.clip(rng.geometric(0.18), 1, 20))
    wobble = rng.uniform(0.0, 0.006)
    strokes: list[np.ndarray] = []
    kinds = ("polyline", "closed", "arc", "scribble", "zigzag")
    probs = (0.42, 0.16, 0.22, 0.08, 0.12)
    for _ in range(n_strokes):
        kind = kinds[int(rng.choice(len(kinds), p=probs))]
        anchor = rng.uniform(0.15, 0.85, 2)
        if kind == "polyline":
            stroke = _attach(rng, _polyline(rng, anchor), strokes)
        elif kind == "closed":
            stroke = _closed_polygon(rng, anchor)
        elif kind == "arc":
            stroke = _arc(rng, anchor)
        elif kind == "scribble":
            stroke = _attach(rng, _scribble(rng, anchor), strokes)
        else:
            stroke = _attach(rng, _zigzag(rng, anchor), strokes)
        stroke = _jitter(_densify(stroke, 0.02), rng, wobble)
        strokes.append(stroke.astype(np.float32))
    return strokes, did
