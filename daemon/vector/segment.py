"""Segmentation stage of the vectoriser (§3.3.1): grey sketch -> per-pixel class probabilities.

`Segmenter.predict` takes an H×W uint8 image of dark ink on white paper and
returns float32 probabilities (3,H,W) for background, edge and vertex. The
net is fully convolutional: the image is padded with blank paper to a size
the net accepts and the result cropped back. Large images run in overlapping
tiles so that memory stays bounded; each tile keeps a margin wider than the
features that matter at its border, and only its centre is kept.

The net runs on ONNX Runtime when it is installed (an ONNX copy is traced once per
weights file and cached, see daemon/onnx_cache.py): 1.4-1.7x faster than eager torch
on 2 CPU cores (benchmarks/bench_seg.py). DHI_SEG_BACKEND=torch keeps eager torch.
"""

from __future__ import annotations

import logging
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from daemon.weights import ModelStatus, WeightsError, load_state, record

log = logging.getLogger("dhi.vector.segment")

CLASSES = ("background", "edge", "vertex")
TILE = 1024  # px; larger images run tile by tile
TILE_MARGIN = 64  # px of context each tile keeps on every side
THREADS = max(1, int(os.environ.get("DHI_SEG_THREADS", "2")))  # the target laptop: 2 cores


class SegmentError(ValueError):
    """A bad image given to the segmenter (wrong type, shape or size)."""


@dataclass
class Segmenter:
    model: Any  # daemon.models.seg_unet.SegUNet, fused and in eval mode
    spec: Any  # NetSpec
    card: dict[str, Any]
    name: str = "seg"
    session: Any = None  # an ONNX Runtime session of the same net, when in use
    backend: str = "torch"

    @classmethod
    def load(cls, name: str = "seg", weights_dir: Path | None = None) -> Segmenter:
        """Load shipped weights by name (sha256 checked) and record the model's status."""
        from daemon.models.seg_unet import NetConfigError, NetSpec, SegUNet, fuse_batchnorm

        try:
            state, card = load_state(name, weights_dir)
            spec = NetSpec.from_json(card.get("net", {}))
            model = SegUNet(spec)
            model.load_state_dict({k: v.float() for k, v in state.items()})
        except (WeightsError, NetConfigError, RuntimeError, KeyError, TypeError) as exc:
            reason = str(exc).splitlines()[0]
            record(ModelStatus(name, "fp16", None, False, reason))
            raise WeightsError(f"segmentation model {name!r} cannot be used: {reason}") from None
        model.eval()
        fuse_batchnorm(model)
        sha = card.get("sha256")
        seg = cls(model=model, spec=spec, card=card, name=name)
        seg.attach_onnx()
        record(ModelStatus(name, card.get("variant", "fp16"), sha, True, "", seg.card))
        return seg

    def attach_onnx(self) -> None:
        """Run on ONNX Runtime from now on, unless it is missing or DHI_SEG_BACKEND=torch."""
        from daemon import onnx_cache

        if onnx_cache.backend_wanted("DHI_SEG_BACKEND") != "onnx":
            return
        try:
            path = onnx_cache.ensure_exported(
                onnx_cache.cached_path(self.name, self.card.get("sha256")), self.export_onnx
            )
            self.session = onnx_cache.cpu_session(path, THREADS)
            self.backend = "onnxruntime"
        except Exception as exc:  # noqa: BLE001 - eager torch keeps serving
            log.warning(
                "segmentation model %s stays on torch: ONNX Runtime failed (%s)", self.name, exc
            )
        self.card = {**self.card, "backend": self.backend}

    def export_onnx(self, path: Path) -> None:
        import warnings

        import torch

        from daemon import onnx_cache

        x = torch.ones(1, 1, self.spec.valid_size(64), self.spec.valid_size(64))
        axes = {
            "x": {0: "batch", 2: "height", 3: "width"},
            "logits": {0: "batch", 2: "height", 3: "width"},
        }
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notices
            torch.onnx.export(
                self.model,
                (x,),
                str(path),
                input_names=["x"],
                output_names=["logits"],
                dynamic_axes=axes,
                opset_version=onnx_cache.OPSET,
                dynamo=False,
            )

    def padded_shape(self, h: int, w: int) -> tuple[int, int]:
        return self.spec.valid_size(h), self.spec.valid_size(w)

    def _run(self, gray: np.ndarray) -> np.ndarray:
        import torch

        from daemon.models.seg_unet import image_to_tensor

        h, w = gray.shape
        ph, pw = self.padded_shape(h, w)
        canvas = np.full((ph, pw), 255, dtype=np.uint8)  # pad with blank paper
        canvas[:h, :w] = gray
        with torch.inference_mode():
            x = image_to_tensor(torch.from_numpy(canvas))[None, None]
            if self.session is not None:
                logits = torch.from_numpy(self.session.run(None, {"x": x.numpy()})[0])
            else:
                logits = self.model(x)
            prob = torch.softmax(logits, dim=1)[0, :, :h, :w]
        return prob.numpy().astype(np.float32)

    def predict(self, gray: np.ndarray) -> np.ndarray:
        gray = check_gray(gray)
        h, w = gray.shape
        if h <= TILE and w <= TILE:
            return self._run(gray)
        out = np.zeros((3, h, w), dtype=np.float32)
        step = TILE - 2 * TILE_MARGIN
        for y0 in range(0, h, step):
            for x0 in range(0, w, step):
                # Crop with context, run, keep the tile's centre.
                ya, xa = max(0, y0 - TILE_MARGIN), max(0, x0 - TILE_MARGIN)
                yb, xb = min(h, y0 + step + TILE_MARGIN), min(w, x0 + step + TILE_MARGIN)
                prob = self._run(gray[ya:yb, xa:xb])
                y1, x1 = min(h, y0 + step), min(w, x0 + step)
                out[:, y0:y1, x0:x1] = prob[:, y0 - ya : y1 - ya, x0 - xa : x1 - xa]
        return out


def check_gray(gray: Any) -> np.ndarray:
    """Accept H×W (or H×W×1) uint8; name what is wrong otherwise."""
    if not isinstance(gray, np.ndarray):
        raise SegmentError(f"the image must be a numpy array, not {type(gray).__name__}")
    if gray.ndim == 3 and gray.shape[2] == 1:
        gray = gray[:, :, 0]
    if gray.ndim != 2:
        raise SegmentError(
            f"the image must be one grey channel (H×W), not shape {gray.shape}: "
            "convert it with daemon.imageio.to_gray_on_white first"
        )
    if gray.dtype != np.uint8:
        raise SegmentError(f"the image must be uint8, not {gray.dtype}")
    if min(gray.shape) < 1:
        raise SegmentError(f"the image is empty ({gray.shape[0]}×{gray.shape[1]})")
    return np.ascontiguousarray(gray)


_DEFAULT: Segmenter | None = None
_DEFAULT_LOCK = threading.Lock()


def load_default(name: str = "seg") -> Segmenter | None:
    """The shipped segmenter, loaded once; None (status recorded as unavailable) if it cannot load."""
    global _DEFAULT
    with _DEFAULT_LOCK:
        if _DEFAULT is not None and _DEFAULT.name == name:
            return _DEFAULT
        try:
            _DEFAULT = Segmenter.load(name)
        except WeightsError as exc:
            log.warning("segmentation model unavailable: %s", exc)
            return None
        return _DEFAULT
