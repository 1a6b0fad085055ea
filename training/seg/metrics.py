"""Segmentation metrics: per-class IoU, mean IoU, and vertex recall per connected component.

IoU is accumulated over a whole set (a confusion matrix), not averaged per
image, so a few near-empty images cannot swing it. Vertex recall counts the
ground-truth vertex blobs (connected components of the vertex label) whose
centroid has a predicted vertex blob's centroid within `radius` pixels: the
centroids are exactly what the vertex stage (Eq. 3.4) uses.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

K = 3
CLASS_NAMES = ("background", "edge", "vertex")


def confusion(pred: np.ndarray, truth: np.ndarray, k: int = K) -> np.ndarray:
    idx = truth.astype(np.int64).ravel() * k + pred.astype(np.int64).ravel()
    return np.bincount(idx, minlength=k * k).reshape(k, k)


def iou_from_confusion(cm: np.ndarray) -> np.ndarray:
    tp = np.diag(cm).astype(np.float64)
    denom = cm.sum(axis=0) + cm.sum(axis=1) - tp
    return np.where(denom > 0, tp / np.maximum(denom, 1), np.nan)


def blob_centroids(mask: np.ndarray) -> np.ndarray:
    """Centroids (x, y) of the 8-connected components of a binary mask."""
    n, _, _, cents = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    return cents[1:n].astype(np.float64).reshape(-1, 2)


def vertex_matches(
    pred: np.ndarray, truth: np.ndarray, radius: float = 3.0
) -> tuple[int, int, int]:
    """(recalled GT blobs, GT blobs, predicted blobs) for one image."""
    gt = blob_centroids(truth == 2)
    pr = blob_centroids(pred == 2)
    if len(gt) == 0 or len(pr) == 0:
        return 0, len(gt), len(pr)
    dist, _ = cKDTree(pr).query(gt, k=1)
    return int((dist <= radius).sum()), len(gt), len(pr)


@dataclass
class SegScore:
    cm: np.ndarray = field(default_factory=lambda: np.zeros((K, K), dtype=np.int64))
    recalled: int = 0
    gt_blobs: int = 0
    pred_blobs: int = 0
    images: int = 0

    def add(self, pred: np.ndarray, truth: np.ndarray, radius: float = 3.0) -> None:
        self.cm += confusion(pred, truth)
        r, g, p = vertex_matches(pred, truth, radius)
        self.recalled += r
        self.gt_blobs += g
        self.pred_blobs += p
        self.images += 1

    def merge(self, other: SegScore) -> None:
        self.cm += other.cm
        self.recalled += other.recalled
        self.gt_blobs += other.gt_blobs
        self.pred_blobs += other.pred_blobs
        self.images += other.images

    def summary(self) -> dict[str, float]:
        iou = iou_from_confusion(self.cm)
        out = {f"iou_{name}": float(v) for name, v in zip(CLASS_NAMES, iou, strict=True)}
        out["miou"] = float(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan")
        out["vertex_recall"] = self.recalled / self.gt_blobs if self.gt_blobs else float("nan")
        out["pixel_accuracy"] = float(np.trace(self.cm) / max(self.cm.sum(), 1))
        out["images"] = self.images
        return out
