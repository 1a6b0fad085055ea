"""Vertices (thesis Eq. 3.4): probability-weighted centroids of the vertex mask's islands.

Pixel-centre convention: the centre of pixel (row r, column c) is the point (x=c, y=r).

Two distinct vertices closer than a blob's diameter merge into one peanut-shaped island. We
split such an island where it has a waist: its distance transform then has two plateaus that a
threshold at half the island's peak separates, and every pixel goes to the nearest core.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage


@dataclass
class Vertices:
    """The vertex set V and, for each vertex, the pixels (its island) it came from."""

    points: np.ndarray  # (N, 2) float32 (x, y)
    labels: np.ndarray  # H x W int32: 0 off-island, k + 1 on vertex k's island

    def __len__(self) -> int:
        return len(self.points)


def _split_island(island: np.ndarray, core_fraction: float) -> np.ndarray | None:
    """Sub-labels (1..k) of an island with a waist, or None when it is one blob."""
    # Pad so that the slice border counts as background for the distance transform.
    padded = np.pad(island.astype(np.uint8), 1)
    dist = cv2.distanceTransform(padded, cv2.DIST_L2, 3)[1:-1, 1:-1]
    peak = float(dist.max())
    if peak < 1.5:  # too thin to have a meaningful waist
        return None
    cores, k = ndimage.label(dist >= core_fraction * peak, structure=np.ones((3, 3)))
    if k < 2:
        return None
    # Each island pixel joins its nearest core.
    _, (ri, ci) = ndimage.distance_transform_edt(cores == 0, return_indices=True)
    return np.where(island, cores[ri, ci], 0).astype(np.int32)


def find_vertices(
    p_vertex: np.ndarray,
    threshold: float = 0.5,
    min_area: int = 2,
    core_fraction: float = 0.5,
) -> Vertices:
    """Vertices of a vertex-probability map (H x W float in [0, 1]).

    Islands are the 8-connected components of ``p_vertex > threshold`` with at least
    ``min_area`` pixels; each yields one vertex at its ``p``-weighted centroid, or several when
    it has a waist (see the module docstring).
    """
    prob = np.asarray(p_vertex, dtype=np.float32)
    binary = prob > threshold
    islands, n = ndimage.label(binary, structure=np.ones((3, 3)))
    if n == 0:
        return Vertices(np.zeros((0, 2), np.float32), np.zeros(prob.shape, np.int32))
    areas = np.bincount(islands.ravel(), minlength=n + 1)
    labels = np.zeros(prob.shape, np.int32)
    next_label = 1
    # Islands much larger than the typical one are the ones that may hold several vertices.
    typical = float(np.median(areas[1:][areas[1:] >= min_area])) if (areas[1:] >= min_area).any() else 0
    slices = ndimage.find_objects(islands)
    for k, sl in enumerate(slices, start=1):
        if sl is None or areas[k] < min_area:
            continue
        island = islands[sl] == k
        sub = _split_island(island, core_fraction) if areas[k] > 1.5 * typical else None
        if sub is None:
            labels[sl][island] = next_label
            next_label += 1
        else:
            m = int(sub.max())
            labels[sl][island] = sub[island] + next_label - 1
            next_label += m
    count = next_label - 1
    rows, cols = np.nonzero(labels)
    lab = labels[rows, cols]
    w = prob[rows, cols].astype(np.float64)
    wsum = np.bincount(lab, weights=w, minlength=count + 1)[1:]
    x = np.bincount(lab, weights=w * cols, minlength=count + 1)[1:] / wsum
    y = np.bincount(lab, weights=w * rows, minlength=count + 1)[1:] / wsum
    return Vertices(np.stack([x, y], axis=1).astype(np.float32), labels)
