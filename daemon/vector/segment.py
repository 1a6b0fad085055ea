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
On CUDA (`dhi serve --device cuda`, daemon/device.py) it runs as eager torch in fp16 instead:
the ONNX Runtime we ship is the CPU build. `predict_batch` segments several images of one
padded size in one forward pass (Studio mode's request batching, daemon/vector/ops.py).
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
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
    # The daemon device (and dtype) the eager net last followed, and where it is now: the
    # net starts on the CPU in fp32 and moves once when `dhi serve --device` says otherwise.
    _followed: tuple[str, str] = field(default=("cpu", "torch.float32"), init=False, repr=False)
    _where: str = field(default="cpu", init=False, repr=False)
    _dtype: Any = field(default=None, init=False, repr=False)  # None: fp32
    _cpu_dtype: Any = field(default=None, init=False, repr=False)  # on the CPU; None: fp32
    _channels_last: bool = field(default=False, init=False, repr=False)  # `device.place`
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)
    _bad_threshold_told: bool = field(default=False, init=False, repr=False)

    @property
    def vertex_threshold(self) -> float | None:
        """The p_vertex level the graph stage cuts this net's islands at, where its card
        records one (``graph``, calibrated on the validation split); None: the default."""
        graph = self.card.get("graph")
        value = graph.get("vertex_threshold") if isinstance(graph, dict) else None
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < 1:
            # A hand-edited card must not stop vectorising: say so once and use the default.
            if not self._bad_threshold_told:
                log.warning(
                    "ignoring %s.json graph.vertex_threshold=%r (not in (0, 1))", self.name, value
                )
                self._bad_threshold_told = True
            return None
        return float(value)

    @classmethod
    def load(cls, name: str = "seg", weights_dir: Path | None = None) -> Segmenter:
        """Load shipped weights by name (sha256 checked) and record the model's status."""
        from daemon.models.seg_unet import fuse_batchnorm

        model, spec, card = load_net(name, weights_dir)
        model.eval()
        fuse_batchnorm(model)
        sha = card.get("sha256")
        seg = cls(model=model, spec=spec, card=card, name=name)
        seg.pick_backend()
        record(ModelStatus(name, card.get("variant", "fp16"), sha, True, "", seg.card))
        return seg

    def pick_backend(self) -> None:
        """Pick the CPU backend (daemon/onnx_cache.py `backend_wanted`): bf16 eager torch on a
        CPU with native bf16, else ONNX Runtime, unless it is missing or
        DHI_SEG_BACKEND says otherwise. On CUDA the net moves to the GPU in fp16 instead
        (ONNX Runtime here is CPU-only)."""
        import torch

        from daemon import device, onnx_cache

        if device.is_cuda():
            self._on_device()
            return
        wanted = onnx_cache.backend_wanted("DHI_SEG_BACKEND")
        if wanted == "bf16":
            self._cpu_dtype = torch.bfloat16
            self.to_device("cpu", torch.bfloat16)
            self._followed = ("cpu", str(torch.bfloat16))
            return
        if wanted != "onnx":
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

    @property
    def stride(self) -> int:
        return self.spec.stride

    def padded_shape(self, h: int, w: int) -> tuple[int, int]:
        return self.spec.valid_size(h), self.spec.valid_size(w)

    # ---- device ---------------------------------------------------------------------------

    def to_device(self, where: str, dtype: Any) -> None:
        """Move the eager net to a device and dtype. Anywhere but the CPU in fp32 it runs as
        eager torch (the ONNX session, fp32 on the CPU, is bypassed); its inputs follow and
        its probabilities come back as fp32 numpy (layout: `device.place`)."""
        import torch

        from daemon import device

        with self._lock:
            self._channels_last = device.place(self.model, where, dtype)
            self._where, self._dtype = where, dtype
            if where == "cpu" and dtype == torch.float32:
                self.backend = "onnxruntime" if self.session is not None else "torch"
            else:
                self.backend = f"torch-{where}-{device.precision_name(dtype)}"
            self.card = {**self.card, "backend": self.backend}

    def _on_device(self) -> None:
        """Follow the daemon's device (`dhi serve --device`), once: fp16 on CUDA, and on the
        CPU the precision `pick_backend` chose. Lazy, so a process that never segments never
        claims GPU memory."""
        from daemon import device

        dtype = device.dtype() if device.is_cuda() or self._cpu_dtype is None else self._cpu_dtype
        want = (device.current(), str(dtype))
        if self._followed != want:
            self.to_device(want[0], dtype)
            self._followed = want

    def _uses_onnx(self) -> bool:
        return self.session is not None and self._where == "cpu" and self._dtype in (None, _fp32())

    def _forward(self, canvases: np.ndarray) -> np.ndarray:
        """(B, H, W) uint8 padded canvases -> (B, 3, H, W) fp32 class probabilities."""
        import torch

        from daemon.models.seg_unet import image_to_tensor

        self._on_device()
        with torch.inference_mode():
            if self._uses_onnx():
                x = image_to_tensor(torch.from_numpy(canvases))[:, None]
                logits = torch.from_numpy(self.session.run(None, {"x": x.numpy()})[0])
            else:
                # uint8 crosses to the device (a quarter of the bytes), is scaled there in
                # fp32 as on the CPU, then cast to the net's dtype.
                x = image_to_tensor(torch.from_numpy(canvases).to(self._where))[:, None]
                x = x.to(self._dtype or torch.float32)
                if self._channels_last:
                    x = x.contiguous(memory_format=torch.channels_last)
                logits = self.model(x).float()
            # Softmax in fp32: in fp16 the small classes' probabilities would lose digits.
            prob = torch.softmax(logits, dim=1).cpu()
        return prob.numpy()

    def _run_many(self, grays: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Images of one padded size, padded with blank paper, in one forward pass."""
        ph, pw = self.padded_shape(*grays[0].shape)
        canvases = np.full((len(grays), ph, pw), 255, dtype=np.uint8)
        for canvas, gray in zip(canvases, grays, strict=True):
            if self.padded_shape(*gray.shape) != (ph, pw):
                raise SegmentError(f"a {gray.shape} image does not pad to {ph}x{pw}")
            canvas[: gray.shape[0], : gray.shape[1]] = gray
        prob = self._forward(canvases)
        return [
            prob[i, :, : g.shape[0], : g.shape[1]].astype(np.float32) for i, g in enumerate(grays)
        ]

    def _run(self, gray: np.ndarray) -> np.ndarray:
        return self._run_many([gray])[0]

    def warm_up(self, side: int = 256, batch: int = 1) -> None:
        """One forward pass at a typical size: CUDA initialises its context and picks its
        kernels before the first artist waits."""
        self._run_many([np.full((side, side), 255, np.uint8)] * batch)

    def predict_batch(self, grays: Sequence[np.ndarray]) -> list[np.ndarray]:
        """`predict` for several images at once: those of one padded size that fit in a tile
        go through the net as one batch; larger (tiled) images run one by one. Each image
        gets what `predict` gives it alone, up to the float summation order of a batch."""
        checked = [check_gray(g) for g in grays]
        out: list[np.ndarray | None] = [None] * len(checked)
        groups: dict[tuple[int, int], list[int]] = {}
        for i, gray in enumerate(checked):
            h, w = gray.shape
            if h <= TILE and w <= TILE:
                groups.setdefault(self.padded_shape(h, w), []).append(i)
            else:
                out[i] = self.predict(gray)
        for idx in groups.values():
            for i, prob in zip(idx, self._run_many([checked[i] for i in idx]), strict=True):
                out[i] = prob
        return [p for p in out if p is not None]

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


def load_net(name: str = "seg", weights_dir: Path | None = None) -> tuple[Any, Any, dict]:
    """The net of shipped weights `name` (sha256 checked, weights_only), its spec and card;
    a missing or broken file is recorded as unavailable and raises WeightsError."""
    from daemon.models.seg_unet import NetConfigError, NetSpec, SegUNet

    try:
        state, card = load_state(name, weights_dir)
        spec = NetSpec.from_json(card.get("net", {}))
        model = SegUNet(spec)
        model.load_state_dict({k: v.float() for k, v in state.items()})
    except (WeightsError, NetConfigError, RuntimeError, KeyError, TypeError) as exc:
        reason = str(exc).splitlines()[0]
        record(ModelStatus(name, "fp16", None, False, reason))
        raise WeightsError(f"segmentation model {name!r} cannot be used: {reason}") from None
    return model, spec, card


def check_weights(name: str = "seg", weights_dir: Path | None = None) -> bool:
    """Load and verify the weights at daemon start so that `info` lists the model (or why it
    is unavailable), without building the ONNX copy: the worker that first vectorises does."""
    try:
        _, _, card = load_net(name, weights_dir)
    except WeightsError as exc:
        log.warning("%s", exc)
        return False
    record(ModelStatus(name, card.get("variant", "fp16"), card.get("sha256"), True, "", card))
    return True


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


def _fp32() -> Any:
    import torch

    return torch.float32


@lru_cache(maxsize=4)
def _card_spec(name: str) -> Any:
    from daemon.models.seg_unet import NetConfigError, NetSpec
    from daemon.weights import read_card

    try:
        return NetSpec.from_json(read_card(name).get("net", {}))
    except (WeightsError, NetConfigError, KeyError, TypeError, AttributeError):
        return None


def padded_shape_for(h: int, w: int, name: str = "seg") -> tuple[int, int] | None:
    """The padded size the shipped net gives an h x w image, from its model card alone (no
    weights loaded: the daemon computes batch keys with it); None without a usable card
    or for an image large enough to run in tiles."""
    spec = _card_spec(name)
    if spec is None or h > TILE or w > TILE:
        return None
    return spec.valid_size(h), spec.valid_size(w)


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
