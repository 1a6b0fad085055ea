"""Hatching inference on an artist's canvas of any size (thesis §4.5-4.6, DHI issue 7).

The models learn on square frames in which the object fills a typical fraction of the
frame, with room around it for the cast shadow. A canvas is brought into that framing:

1. **crop** to the ink's bounding box plus a margin for the shadow, as a square frame
   whose side is the box's long side / the training fill ratio (keeping the aspect);
2. **resize** the frame to the working resolution (the model's training size by default);
3. **infer** in one pass, or for larger working resolutions in overlapping tiles blended
   with raised-cosine weights, so that no seam shows; the gnomon hint and one texture
   window shared by all tiles make every tile see the same conditions;
4. **map back** to canvas pixels. The result is exactly the canvas size: an RGBA layer of
   black ink whose alpha carries the hatching (the artist's own lines are removed from it,
   so it composites over them), optionally the SP masks.
"""

from __future__ import annotations

import copy
import math
import threading
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from daemon import device
from daemon.models.hatch_nets import (
    MASKS,
    HatchNetConfig,
    build_generator,
    make_noise,
    noise_layers,
    noise_masks,
)
from daemon.onnx_cache import OPSET
from daemon.paper import level_paper, uneven_paper_warning

INK_THRESHOLD = 0.25  # ink fraction above which a pixel counts as a drawn line
DEFAULT_FILL = 0.55  # long side of the object's box / frame side, when the card has none
MAX_WORKING = 2048  # largest working resolution (model pixels per frame side)
TAM_REFERENCE_SIZE = 256  # texture sets are drawn for frames of this size


class HatchInputError(ValueError):
    """Bad input to the hatching pipeline; the message says what to change."""


@dataclass
class Framing:
    """Where objects sit in a training frame (measured on the training contours)."""

    fill: float = DEFAULT_FILL  # box long side / frame side
    center: tuple[float, float] = (0.5, 0.5)  # box centre (y, x) as a fraction of the frame

    @classmethod
    def from_card(cls, card: dict[str, Any]) -> Framing:
        f = card.get("framing") or {}
        fill = float(f.get("fill", DEFAULT_FILL))
        cy, cx = f.get("center", (0.5, 0.5))
        if not 0.05 <= fill <= 1.0:
            fill = DEFAULT_FILL
        return cls(fill, (float(cy), float(cx)))


@dataclass
class HatchResult:
    layer: np.ndarray  # H x W x 4 uint8: black ink, alpha = hatching
    sketch: np.ndarray  # H x W uint8 grey: the completed sketch as the model drew it
    masks: dict[str, np.ndarray] = field(default_factory=dict)  # SP/SE: H x W uint8 each
    info: dict[str, Any] = field(default_factory=dict)


def pad_unit(x: np.ndarray, multiple: int) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """Pad (B, C, H, W) [-1, 1] arrays with white paper up to a multiple; return the crop."""
    h, w = x.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    top, left = ph // 2, pw // 2
    if ph or pw:
        x = np.pad(x, ((0, 0), (0, 0), (top, ph - top), (left, pw - left)), constant_values=1.0)
    return np.ascontiguousarray(x, np.float32), (top, top + h, left, left + w)


class OnnxGraph(torch.nn.Module):
    """The generator with its dropout keep-masks as explicit inputs (ones = no noise)."""

    def __init__(self, gen: torch.nn.Module) -> None:
        super().__init__()
        self.gen = gen.eval()

    def forward(self, cnt, ill, tex, *noise):  # noqa: ANN001, ANN201 - traced
        with noise_masks(self.gen, list(noise)):
            out = self.gen(cnt, ill, tex)
        return tuple(out[k] for k in sorted(out))


def export_onnx(gen: torch.nn.Module, path: Path, size: int = 128) -> Path:
    """Trace a copy of `gen` to ONNX, dynamic batch and size (needs the `onnx` package)."""
    gen = copy.deepcopy(gen).eval()  # tracing sets noise masks: never on the live model
    layers = noise_layers(gen)
    x = tuple(torch.ones(1, c, size, size) for c in (1, 1, 4))
    noise = [torch.ones(1, c, size // f, size // f) for _, c, f in layers]
    with torch.no_grad():
        outputs = sorted(gen(*x))
    names = ["cnt", "ill", "tex"] + [f"noise{i}" for i in range(len(noise))]
    axes = {n: {0: "batch", 2: "height", 3: "width"} for n in names + outputs}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notices
        torch.onnx.export(
            OnnxGraph(gen),
            (*x, *noise),
            str(path),
            input_names=names,
            output_names=outputs,
            dynamic_axes=axes,
            opset_version=OPSET,
            dynamo=False,
        )
    return path


class OnnxRunner:
    """The same generator exported to ONNX (noise masks are graph inputs), run by ONNX Runtime."""

    def __init__(self, path: str, threads: int) -> None:
        from daemon.onnx_cache import cpu_session

        self.session = cpu_session(path, threads)
        self.inputs = [i.name for i in self.session.get_inputs()]
        self.outputs = [o.name for o in self.session.get_outputs()]

    def run(self, arrays: list[np.ndarray], noise: list[np.ndarray]) -> dict[str, np.ndarray]:
        feeds = dict(zip(self.inputs, [*arrays, *noise], strict=True))
        return dict(zip(self.outputs, self.session.run(None, feeds), strict=True))


class HatchModel:
    """A loaded generator with its card: `run(cnt, ill, tex, seed)` on [-1, 1] arrays.

    Runs on ONNX Runtime once `use_onnx` is given its traced copy (it measured
    faster than eager torch on these CPUs, see benchmarks/bench_hatch.py), else
    on eager torch; both take the same seeded dropout masks, so a seed means the same.
    """

    def __init__(self, gen: torch.nn.Module, cfg: HatchNetConfig, card: dict[str, Any]):
        self.gen = gen.eval()
        self.cfg = cfg
        self.card = card
        self.size = int(card.get("input_size", 256))
        self.framing = Framing.from_card(card)
        self.onnx: OnnxRunner | None = None
        self.backend = "torch"
        self.backend_note = ""
        self._lock = threading.Lock()  # noise masks live on the modules during a call
        self._device = "cpu"  # the daemon device `gen` was last moved for
        self._where, self._dtype = "cpu", torch.float32  # where `gen` is now
        self._cpu_dtype = torch.float32  # the precision on the CPU (bf16 where native)
        self._channels_last = False
        self._layers = noise_layers(self.gen)  # the modules never change after loading

    @classmethod
    def from_state(cls, state: dict[str, Any], card: dict[str, Any]) -> HatchModel:
        cfg = HatchNetConfig.from_dict(card["net"])
        gen = build_generator(cfg)
        state = {k: v.float() if v.is_floating_point() else v for k, v in state.items()}
        gen.load_state_dict(state)
        return cls(gen, cfg, card)

    def use_onnx(self, path: str, threads: int = 2) -> None:
        self.onnx = OnnxRunner(path, threads)
        self.backend = "onnxruntime"

    @property
    def has_masks(self) -> bool:
        return self.cfg.variant != "dm"

    def to_device(self, where: str, dtype: torch.dtype) -> None:
        """Move the eager generator to a device and dtype; its inputs and dropout masks
        follow, and its outputs come back as fp32 numpy (what the rest of the pipeline uses;
        layout: `device.place`)."""
        self._channels_last = device.place(self.gen, where, dtype)
        self._where, self._dtype = where, dtype
        if where != "cpu" or dtype != torch.float32:
            self.backend = f"torch-{where}-{device.precision_name(dtype)}"

    def use_cpu_bf16(self) -> None:
        """Run on the CPU in bfloat16 from now on (and again whenever the daemon's device
        comes back to the CPU): for CPUs with native bf16, see onnx_cache.backend_wanted."""
        with self._lock:
            self._cpu_dtype = torch.bfloat16
            self.onnx = None
            self.to_device("cpu", torch.bfloat16)

    def _on_device(self) -> None:
        """Follow the daemon's device (`dhi serve --device`), once: fp16 on CUDA, and on the
        CPU the precision chosen at load. Lazy, so a daemon whose models run in worker
        processes never claims GPU memory itself."""
        want = device.current()
        if self._device != want:
            self.to_device(want, device.dtype() if device.is_cuda() else self._cpu_dtype)
            self._device = want

    def _noise(
        self, b: int, h: int, w: int, seed: int | Sequence[int | None] | None
    ) -> list[np.ndarray] | None:
        """Dropout keep-masks at padded size h x w. One int seeds the whole batch (the tiles
        of one canvas); a sequence gives each sample its own seed, so a batch of requests
        gets exactly the noise each would get alone (None entries: no noise); None: off."""
        if seed is None:
            return None
        layers = self._layers
        if isinstance(seed, int):
            return make_noise(self.gen, b, h, w, seed, layers)
        if len(seed) != b:
            raise ValueError(f"{len(seed)} seeds for a batch of {b}")
        parts = [
            make_noise(self.gen, 1, h, w, s, layers)
            if s is not None
            else [np.ones((1, c, h // f, w // f), np.float32) for _, c, f in layers]
            for s in seed
        ]
        return [np.concatenate(ms, axis=0) for ms in zip(*parts, strict=True)]

    @torch.no_grad()
    def run(
        self,
        cnt: np.ndarray,
        ill: np.ndarray,
        tex: np.ndarray,
        seed: int | Sequence[int | None] | None,
    ) -> dict[str, np.ndarray]:
        """Batched arrays in [-1, 1]: cnt, ill (B,1,H,W), tex (B,4,H,W) -> outputs (B,C,H,W).

        `seed` None: no dropout noise (the mean prediction); an int: seeded noise for the
        batch; a sequence of B seeds: each sample's own noise (see `_noise`).
        """
        padded = [pad_unit(a, self.cfg.multiple) for a in (cnt, ill, tex)]
        arrays = [p[0] for p in padded]
        y0, y1, x0, x1 = padded[0][1]
        b, _, h, w = arrays[0].shape
        masks = self._noise(b, h, w, seed)
        if self.onnx is not None:
            if masks is None:
                masks = [np.ones((b, c, h // f, w // f), np.float32) for _, c, f in self._layers]
            out = self.onnx.run(arrays, masks)
        else:
            with self._lock:
                self._on_device()
                dev, dt = torch.device(self._where), self._dtype
                noise = None if masks is None else [torch.from_numpy(m).to(dev, dt) for m in masks]
                inputs = [torch.from_numpy(a).to(dev, dt) for a in arrays]
                if self._channels_last:
                    inputs = [t.contiguous(memory_format=torch.channels_last) for t in inputs]
                with noise_masks(self.gen, noise):
                    res = self.gen(*inputs)
                out = {k: v.float().cpu().numpy() for k, v in res.items()}
        return {k: v[:, :, y0:y1, x0:x1] for k, v in out.items()}


# ---- canvas preparation -------------------------------------------------------------------


def ink_of(grey: np.ndarray) -> np.ndarray:
    """Ink coverage in [0, 1] of a grey-on-white uint8 image."""
    return 1.0 - grey.astype(np.float32) / 255.0


MOSTLY_INK = 0.5  # a contour drawing is mostly paper; over half the canvas inked is no contour


def canvas_warnings(ink: np.ndarray) -> list[str]:
    """What the user should hear about a canvas that hatches but cannot be a contour drawing."""
    fraction = float(np.mean(ink > INK_THRESHOLD)) if ink.size else 0.0
    if fraction <= MOSTLY_INK:
        return []
    return [
        f"the contour layer is {fraction:.0%} ink: DHI hatches dark contour lines on a light "
        "background, so the hatching will be meaningless; if the lines are light on dark, "
        "invert the layer first (GIMP: Colors ▸ Invert)"
    ]


def ink_bbox(ink: np.ndarray) -> tuple[int, int, int, int] | None:
    """(y0, y1, x0, x1) of the drawn lines, or None for an empty canvas."""
    ys, xs = np.nonzero(ink > INK_THRESHOLD)
    if len(ys) == 0:
        return None
    return int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1


HUGE_FRAME_PIXELS = 16 * 1024 * 1024  # a frame above this and 4x its canvas maps by parts


@dataclass
class Frame:
    """A square window onto the canvas (it may reach past the canvas edges)."""

    y0: int
    x0: int
    side: int

    def cut(self, grey: np.ndarray) -> np.ndarray:
        """The window's pixels; outside the canvas is white paper."""
        h, w = grey.shape
        out = np.full((self.side, self.side), 255, np.uint8)
        sy0, sx0 = max(0, self.y0), max(0, self.x0)
        sy1, sx1 = min(h, self.y0 + self.side), min(w, self.x0 + self.side)
        if sy1 > sy0 and sx1 > sx0:
            out[sy0 - self.y0 : sy1 - self.y0, sx0 - self.x0 : sx1 - self.x0] = grey[
                sy0:sy1, sx0:sx1
            ]
        return out

    def paste(self, canvas: np.ndarray, window: np.ndarray) -> None:
        """Write the window's part that lies on the canvas (in place)."""
        h, w = canvas.shape[:2]
        sy0, sx0 = max(0, self.y0), max(0, self.x0)
        sy1, sx1 = min(h, self.y0 + self.side), min(w, self.x0 + self.side)
        if sy1 > sy0 and sx1 > sx0:
            canvas[sy0:sy1, sx0:sx1] = window[
                sy0 - self.y0 : sy1 - self.y0, sx0 - self.x0 : sx1 - self.x0
            ]

    def visible(self, h: int, w: int) -> tuple[int, int, int, int]:
        """(y0, y1, x0, x1) of the frame's part on an h x w canvas (empty when it is off)."""
        sy0, sx0 = max(0, self.y0), max(0, self.x0)
        return (
            sy0,
            max(sy0, min(h, self.y0 + self.side)),
            sx0,
            max(sx0, min(w, self.x0 + self.side)),
        )

    def huge(self, h: int, w: int) -> bool:
        """Whether side² pixels would dwarf the canvas: an elongated drawing (a panorama, a
        1 x 20000 strip) has a frame far larger than itself, and materialising it would cost
        gigabytes. Such frames are mapped through their visible part only."""
        return self.side * self.side > max(4 * h * w, HUGE_FRAME_PIXELS)

    def cut_resized(self, grey: np.ndarray, res: int) -> np.ndarray:
        """`resize(self.cut(grey), res)`, without the side x side window when it is huge."""
        h, w = grey.shape
        if not self.huge(h, w):
            return resize(self.cut(grey), res)
        out = np.full((res, res), 255, np.uint8)
        y0, y1, x0, x1 = self.visible(h, w)
        f = res / self.side
        ty0, tx0 = int(round((y0 - self.y0) * f)), int(round((x0 - self.x0) * f))
        ty1 = min(res, max(ty0 + 1, int(round((y1 - self.y0) * f))))
        tx1 = min(res, max(tx0 + 1, int(round((x1 - self.x0) * f))))
        if y1 > y0 and x1 > x0 and ty1 > ty0 and tx1 > tx0:
            part = cv2.resize(
                grey[y0:y1, x0:x1], (tx1 - tx0, ty1 - ty0), interpolation=cv2.INTER_AREA
            )
            out[ty0:ty1, tx0:tx1] = part
        return out

    def paste_resized(self, canvas: np.ndarray, small: np.ndarray, bilinear: bool = False) -> None:
        """`self.paste(canvas, resize(small, side))` (always bilinear with `bilinear`),
        computing only the part on the canvas when the frame is huge (then side > the
        working size, so the resize is an upsampling, which is bilinear either way)."""
        h, w = canvas.shape[:2]
        if not self.huge(h, w):
            full = (
                cv2.resize(small, (self.side, self.side), interpolation=cv2.INTER_LINEAR)
                if bilinear
                else resize(small, self.side)
            )
            self.paste(canvas, full)
            return
        y0, y1, x0, x1 = self.visible(h, w)
        if y1 <= y0 or x1 <= x0:
            return
        # cv2.resize's bilinear sampling, src = (dst + 0.5) * r - 0.5, for the visible pixels.
        r = small.shape[0] / self.side
        m = np.array(
            [[r, 0, (x0 - self.x0 + 0.5) * r - 0.5], [0, r, (y0 - self.y0 + 0.5) * r - 0.5]],
            np.float64,
        )
        canvas[y0:y1, x0:x1] = cv2.warpAffine(
            small,
            m,
            (x1 - x0, y1 - y0),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )


def frame_for(bbox: tuple[int, int, int, int], framing: Framing) -> Frame:
    """The square frame that shows the box as the training frames show their objects."""
    y0, y1, x0, x1 = bbox
    side = max(8, int(math.ceil(max(y1 - y0, x1 - x0) / framing.fill)))
    cy, cx = (y0 + y1) / 2.0, (x0 + x1) / 2.0
    fy = int(round(cy - framing.center[0] * side))
    fx = int(round(cx - framing.center[1] * side))
    return Frame(fy, fx, side)


def resize(img: np.ndarray, side: int) -> np.ndarray:
    """Square resize; area averaging going down keeps thin lines from vanishing."""
    if img.shape[0] == side and img.shape[1] == side:
        return img
    interp = cv2.INTER_AREA if img.shape[0] > side else cv2.INTER_LINEAR
    return cv2.resize(img, (side, side), interpolation=interp)


def normalise_lines(grey: np.ndarray) -> np.ndarray:
    """Darken faint lines (after heavy downscaling) so the strongest ink is black again."""
    ink = ink_of(grey)
    strong = ink[ink > 0.05]
    if strong.size == 0:
        return grey
    peak = float(np.percentile(strong, 99))
    if peak <= 0.0 or peak >= 0.95:
        return grey
    ink = np.clip(ink / peak, 0.0, 1.0)
    return np.round(255.0 * (1.0 - ink)).astype(np.uint8)


def texture_window(
    tex: np.ndarray,
    h: int,
    w: int,
    rng: np.random.Generator,
    origin: tuple[int, int] | None = None,
) -> np.ndarray:
    """A (4, h, w) window of a (4, H, W) texture set from `origin` (row, col), or from a
    random one; with wrap-around, as the sets are tileable and `tam_render` tiles them."""
    if tex.ndim != 3 or tex.shape[0] != 4:
        raise HatchInputError(f"a texture set must be 4 tone images (4, H, W); got {tex.shape}")
    _, th, tw = tex.shape
    if origin is None:
        y, x = int(rng.integers(0, th)), int(rng.integers(0, tw))
    else:
        y, x = int(origin[0]) % th, int(origin[1]) % tw
    big = np.tile(tex, (1, -(-(h + y) // th), -(-(w + x) // tw)))
    return big[:, y : y + h, x : x + w]


def scale_texture(tex: np.ndarray, scale: float) -> np.ndarray:
    """Texture sets are drawn for 256-pixel frames; smaller frames see them scaled with the
    frame (the synthesis renders its sketches with this same function)."""
    if abs(scale - 1.0) < 1e-6:
        return tex
    h, w = tex.shape[1:]
    size = (max(8, round(w * scale)), max(8, round(h * scale)))
    frozen = not tex.flags.writeable and tex.base is None
    if not frozen or tex.dtype.itemsize * tex.shape[0] * size[0] * size[1] > _SCALED_BYTES // 4:
        return _resize_texture(tex, size, scale < 1)
    key = (id(tex), size)
    with _SCALED_LOCK:
        hit = _SCALED.get(key)
        if hit is None or hit[0] is not tex:
            hit = (tex, _resize_texture(tex, size, scale < 1))
            hit[1].setflags(write=False)
            _SCALED[key] = hit
            while sum(v.nbytes for _, v in _SCALED.values()) > _SCALED_BYTES:
                _SCALED.pop(next(iter(_SCALED)))  # the oldest first
    return hit[1]


# Rescaled copies of read-only texture sets (the daemon's bundled ones), by (id, size): a
# non-integer area resize of a set costs ~2 ms, a tenth of a 256² hatch, and every request
# on the same drawing needs the same one. Each entry holds its source, so the id stays valid.
# Bounded in bytes, since `texture_scale` (up to 16) makes copies of up to 64 MB.
_SCALED: dict[tuple[int, tuple[int, int]], tuple[np.ndarray, np.ndarray]] = {}
_SCALED_BYTES = 48 << 20
_SCALED_LOCK = threading.Lock()


def clear_texture_cache() -> None:
    """Forget the rescaled texture sets (for timing the first request on a drawing)."""
    with _SCALED_LOCK:
        _SCALED.clear()


def _resize_texture(tex: np.ndarray, size: tuple[int, int], down: bool) -> np.ndarray:
    interp = cv2.INTER_AREA if down else cv2.INTER_CUBIC
    return np.stack([cv2.resize(t, size, interpolation=interp) for t in tex])


def to_unit(img: np.ndarray) -> np.ndarray:
    return img.astype(np.float32) * (2.0 / 255.0) - 1.0


def from_unit(x: np.ndarray) -> np.ndarray:
    return np.clip((x + 1.0) * 127.5 + 0.5, 0, 255).astype(np.uint8)


# ---- tiling -------------------------------------------------------------------------------


def tile_starts(length: int, tile: int, overlap: int) -> list[int]:
    """Tile origins covering [0, length) with at least `overlap` pixels shared."""
    if length <= tile:
        return [0]
    step = tile - overlap
    n = int(math.ceil((length - tile) / step)) + 1
    return [round(i * (length - tile) / (n - 1)) for i in range(n)]


def blend_window(tile: int, overlap: int) -> np.ndarray:
    """Raised-cosine weights: 1 in the middle, falling to ~0 across the overlap."""
    i = np.arange(tile, dtype=np.float32) + 0.5
    d = np.minimum(i, tile - i) / max(1, overlap)
    w1 = np.where(d >= 1.0, 1.0, 0.5 - 0.5 * np.cos(np.pi * np.clip(d, 0.0, 1.0)))
    w1 = np.maximum(w1, 1e-3)  # canvas edges: the only tile there still counts
    return np.outer(w1, w1).astype(np.float32)


def infer_working(
    model: HatchModel,
    cnt: np.ndarray,
    ill_tile: np.ndarray,
    tex: np.ndarray,
    seed: int | None,
    tile: int | None = None,
    overlap: int | None = None,
    batch: int = 4,
    progress: Callable[[float, str], None] | None = None,
) -> dict[str, np.ndarray]:
    """Run the model over a square working image (uint8 in), tiled when it is larger
    than `tile`; returns float outputs in [-1, 1] of the working size, (C, R, R)."""
    r = cnt.shape[0]
    tile = tile or model.size
    if r <= tile:
        if ill_tile.shape[0] != r:
            ill_tile = resize(ill_tile, r)
        out = model.run(
            to_unit(cnt)[None, None], to_unit(ill_tile)[None, None], to_unit(tex)[None], seed
        )
        return {k: v[0] for k, v in out.items()}
    overlap = overlap if overlap is not None else tile // 4
    starts = tile_starts(r, tile, overlap)
    spots = [(y, x) for y in starts for x in starts]
    weight = blend_window(tile, overlap)
    acc: dict[str, np.ndarray] = {}
    norm = np.zeros((r, r), np.float32)
    ill = to_unit(ill_tile)[None]
    for b0 in range(0, len(spots), batch):
        chunk = spots[b0 : b0 + batch]
        c = np.stack([to_unit(cnt[y : y + tile, x : x + tile])[None] for y, x in chunk])
        t = np.stack([to_unit(tex[:, y : y + tile, x : x + tile]) for y, x in chunk])
        i = np.stack([ill] * len(chunk))
        out = model.run(c, i, t, None if seed is None else seed + b0)
        for k, v in out.items():
            a = acc.setdefault(k, np.zeros((v.shape[1], r, r), np.float32))
            for n, (y, x) in enumerate(chunk):
                a[:, y : y + tile, x : x + tile] += v[n] * weight
        for y, x in chunk:
            norm[y : y + tile, x : x + tile] += weight
        if progress is not None:
            progress(min(1.0, (b0 + len(chunk)) / len(spots)), "hatching tiles")
    return {k: a / norm for k, a in acc.items()}


# ---- the whole pipeline -------------------------------------------------------------------


@dataclass
class Prepared:
    """A canvas brought into the training framing (steps 1-2), ready for inference."""

    grey: np.ndarray  # the canvas, H x W uint8 grey on white
    ink: np.ndarray  # its ink coverage, H x W float
    bbox: tuple[int, int, int, int]
    frame: Frame
    res: int  # working pixels per frame side
    tile: int  # model pixels per tile side (res when one pass covers the frame)
    cnt: np.ndarray  # (res, res) uint8: the framed contour
    ill: np.ndarray  # (tile, tile) uint8: the illumination hint
    tex: np.ndarray  # (4, res, res) uint8: the texture window
    full_texture: np.ndarray  # (4, h, w) uint8 as given (TAM rendering at canvas size)
    rng: np.random.Generator  # the seed's generator, shared by windowing and rendering
    seed: int | None
    keep_lines: bool
    want_masks: bool
    texture_scale: float | None
    uneven: float = 0.0  # how uneven the paper's lighting was before levelling (grey levels)

    @property
    def single_pass(self) -> bool:
        """One forward pass covers the frame (the default working size): batchable."""
        return self.res <= self.tile


def prepare_canvas(
    model: HatchModel,
    grey: np.ndarray,
    hint: Callable[[int], np.ndarray],
    texture: np.ndarray,
    seed: int | None = 0,
    resolution: int | None = None,
    keep_lines: bool = False,
    want_masks: bool = False,
    texture_scale: float | None = None,
) -> Prepared | HatchResult:
    """Steps 1-2 of `hatch_canvas`; an empty canvas is answered at once (a HatchResult)."""
    if grey.ndim != 2 or grey.dtype != np.uint8:
        raise HatchInputError(f"contour must be H x W uint8 grey, got {grey.shape} {grey.dtype}")
    h, w = grey.shape
    if want_masks and not model.has_masks:
        raise HatchInputError(
            f'variant "{model.cfg.variant}" predicts no illumination masks; use "sp" or "se"'
        )
    # A scanned or photographed contour drawing's lamp fall-off would read as ink.
    grey, uneven = level_paper(grey)
    ink = ink_of(grey)
    bbox = ink_bbox(ink)
    if bbox is None:
        return HatchResult(
            np.zeros((h, w, 4), np.uint8),
            np.full((h, w), 255, np.uint8),
            info={"empty": True, "bbox": None},
        )
    res = int(resolution or model.size)
    if not 32 <= res <= MAX_WORKING:
        raise HatchInputError(f"resolution must be in [32, {MAX_WORKING}], got {res}")
    frame = frame_for(bbox, model.framing)
    rng = np.random.default_rng(None if seed is None else seed)
    cnt = normalise_lines(frame.cut_resized(grey, res))
    tile = min(res, model.size)
    ill = hint(tile)
    if ill.shape != (tile, tile):
        ill = resize(ill, tile)
    if texture.ndim != 3 or texture.shape[0] != 4:
        raise HatchInputError(f"a texture set must be 4 tone images (4, H, W); got {texture.shape}")
    scaled = scale_texture(texture, model.size / TAM_REFERENCE_SIZE)
    tex = texture_window(scaled, res, res, rng)
    return Prepared(
        grey=grey,
        ink=ink,
        bbox=bbox,
        frame=frame,
        res=res,
        tile=tile,
        cnt=cnt,
        ill=ill,
        tex=tex,
        full_texture=texture,
        rng=rng,
        seed=seed,
        keep_lines=keep_lines,
        want_masks=want_masks,
        texture_scale=texture_scale,
        uneven=uneven,
    )


def infer_prepared(
    model: HatchModel,
    preps: Sequence[Prepared],
    progress: Callable[[float, str], None] | None = None,
) -> list[dict[str, np.ndarray]]:
    """Step 3 for several canvases: single-pass ones of the same working size go through
    the network as one batch (Studio mode's request batching), each with its own seed's
    noise, so every canvas gets what it would get alone; tiled ones run one by one."""
    outs: list[dict[str, np.ndarray] | None] = [None] * len(preps)
    groups: dict[int, list[int]] = {}
    for i, p in enumerate(preps):
        if p.single_pass:
            groups.setdefault(p.res, []).append(i)
        else:
            outs[i] = infer_working(model, p.cnt, p.ill, p.tex, p.seed, p.tile, progress=progress)
    for idx in groups.values():
        group = [preps[i] for i in idx]
        out = model.run(
            np.stack([to_unit(p.cnt)[None] for p in group]),
            np.stack([to_unit(p.ill)[None] for p in group]),
            np.stack([to_unit(p.tex) for p in group]),
            [p.seed for p in group],
        )
        for n, i in enumerate(idx):
            outs[i] = {k: v[n] for k, v in out.items()}
    return [o for o in outs if o is not None]


def finish_canvas(model: HatchModel, p: Prepared, out: dict[str, np.ndarray]) -> HatchResult:
    """Step 4: the network's working-size outputs back onto the canvas."""
    h, w = p.grey.shape
    frame = p.frame

    def back(x: np.ndarray) -> np.ndarray:
        canvas = np.full((h, w), 255, np.uint8)
        frame.paste_resized(canvas, from_unit(x))
        return canvas

    if "tones" in out:
        if p.texture_scale is None:
            # Strokes keep their size relative to the object, within the range a caller may
            # ask for: a drawing a few pixels across must not fail on an option it never set.
            scale = min(max(frame.side / TAM_REFERENCE_SIZE, 0.05), 16.0)
        elif 0.05 <= p.texture_scale <= 16:
            scale = p.texture_scale
        else:
            raise HatchInputError(f"texture_scale must be in [0.05, 16], got {p.texture_scale}")
        alpha = render_tones(
            out["tones"], frame, (h, w), scale_texture(p.full_texture, scale), p.rng
        )
        sketch = np.clip(p.grey * (1.0 - alpha) + 0.5, 0, 255).astype(np.uint8)
    else:
        sketch = back(out["sketch"][0])
        alpha = ink_of(sketch)
    # Fade the ink out towards the frame's edge, where the network sees no context, so the
    # frame never shows as a faint rectangle on a larger canvas.
    edge = max(2, frame.side // 25)
    ramp = np.clip(
        (np.minimum(np.arange(frame.side), np.arange(frame.side)[::-1]) + 0.5) / edge, 0, 1
    )
    fade = np.zeros((h, w), np.float32)
    y0, y1, x0, x1 = frame.visible(h, w)  # only the visible part: the frame may be huge
    fade[y0:y1, x0:x1] = np.outer(
        ramp[y0 - frame.y0 : y1 - frame.y0], ramp[x0 - frame.x0 : x1 - frame.x0]
    ).astype(np.float32)
    alpha = alpha * fade
    if not p.keep_lines:
        # The model redraws the contour (slightly moved by resampling): remove it, with a
        # margin of one working pixel, so the layer holds hatching and shadow only.
        scale = frame.side / p.res
        radius = max(1, int(math.ceil(scale)))
        lines = (p.ink > INK_THRESHOLD).astype(np.uint8)
        lines = cv2.dilate(lines, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8))
        alpha = alpha * (1.0 - lines) * (1.0 - p.ink)
    layer = np.zeros((h, w, 4), np.uint8)
    layer[:, :, 3] = np.clip(alpha * 255.0 + 0.5, 0, 255).astype(np.uint8)
    masks = {}
    if p.want_masks:
        masks = {name: back(out["masks"][i]) for i, name in enumerate(MASKS)}
    info = {
        "empty": False,
        "bbox": list(p.bbox),
        "frame": [frame.y0, frame.x0, frame.side],
        "working": p.res,
        "tiles": len(tile_starts(p.res, p.tile, p.tile // 4)) ** 2,
        "warnings": canvas_warnings(p.ink) + ([uneven_paper_warning(p.uneven)] if p.uneven else []),
    }
    return HatchResult(layer, sketch, masks, info)


def hatch_canvas(
    model: HatchModel,
    grey: np.ndarray,
    hint: Callable[[int], np.ndarray],
    texture: np.ndarray,
    seed: int | None = 0,
    resolution: int | None = None,
    keep_lines: bool = False,
    want_masks: bool = False,
    progress: Callable[[float, str], None] | None = None,
    texture_scale: float | None = None,
) -> HatchResult:
    """Hatch a grey-on-white H x W uint8 contour drawing; the layer is exactly H x W.

    `hint(size)` renders the illumination hint (the gnomon) at a size; `texture` is the
    (4, h, w) uint8 tone set; `seed` picks the texture window and the dropout noise
    (None: no noise, the mean prediction); `resolution` is the working size per frame side.
    With the TAM head the predicted tones are re-rendered at canvas resolution with the
    texture scaled by `texture_scale` (canvas pixels per texture pixel; default: strokes keep
    their size relative to the object, as in the training sketches), so strokes stay crisp.
    """
    p = prepare_canvas(
        model, grey, hint, texture, seed, resolution, keep_lines, want_masks, texture_scale
    )
    if isinstance(p, HatchResult):
        return p
    if progress is not None:
        progress(0.1, "hatching")
    out = infer_working(model, p.cnt, p.ill, p.tex, seed, tile=p.tile, progress=progress)
    return finish_canvas(model, p, out)


def render_tones(
    tones: np.ndarray,
    frame: Frame,
    shape: tuple[int, int],
    texture: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """Ink coverage (H x W float) of Eq. 4.1 at canvas resolution: the predicted tone
    probabilities (6, R, R), upsampled over the frame, mix paper, the nested textures tiled
    on the canvas from a seeded origin, and ink. One tone at a time, to bound memory."""
    h, w = shape
    tiled = texture_window(texture, h, w, rng)  # (4, h, w) uint8, screen-space tiling
    alpha = np.zeros((h, w), np.float32)
    nested = None
    for k in range(1, tones.shape[0]):
        p = np.zeros((h, w), np.float32)
        frame.paste_resized(p, tones[k], bilinear=True)
        if k <= tiled.shape[0]:
            nested = tiled[k - 1] if nested is None else np.minimum(nested, tiled[k - 1])
            alpha += p * (1.0 - nested.astype(np.float32) / 255.0)
        else:  # the last tone is ink
            alpha += p
    return np.clip(alpha, 0.0, 1.0)


def composite(grey: np.ndarray, layer: np.ndarray) -> np.ndarray:
    """The artist's lines with the hatching layer laid over them (grey uint8)."""
    a = layer[:, :, 3].astype(np.float32) / 255.0
    ink_rgb = layer[:, :, :3].astype(np.float32).mean(axis=2)
    out = grey.astype(np.float32) * (1.0 - a) + ink_rgb * a
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)
