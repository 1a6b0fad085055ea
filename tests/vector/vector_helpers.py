"""Ground-truth-like drawings for the vectoriser tests, drawn with OpenCV from polylines."""

from __future__ import annotations

import cv2
import numpy as np


def draw(
    polylines: list[list[tuple[float, float]]],
    vertices: list[tuple[float, float]],
    size: int = 128,
    pen: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """(grey image, label map 0/1/2) with vertex discs of radius pen/2 + 2 at ``vertices``."""
    img = np.full((size, size), 255, np.uint8)
    for p in polylines:
        pts = np.int32(np.round(np.asarray(p, np.float64) * 16))
        cv2.polylines(img, [pts], False, 0, pen, cv2.LINE_AA, 4)
    ink = img < 128
    labels = ink.astype(np.uint8)
    r = int(round((pen / 2 + 2) * 16))
    for x, y in vertices:
        cv2.circle(labels, (int(round(x * 16)), int(round(y * 16))), r, 2, -1, cv2.LINE_8, 4)
    return img, labels
