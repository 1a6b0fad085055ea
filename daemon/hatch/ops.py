"""The daemon's `hatch` operation: complete a contour drawing with hatching and shadow.

Args: `azimuth`, `elevation` (degrees, the convention of `daemon.hatch.light`),
`texture` (a bundled texture set's name; or send one buffer per textured tone,
`tex_high`, `tex_mid`, `tex_shade`, `tex_shadow`), `variant` (dm | sp | se),
`seed` (texture window and dropout noise), optional `resolution` (working pixels per
frame side; larger canvases are tiled), `keep_lines`, `masks` (SP/SE only).
Buffer `image`: the contour, any size, grey or RGB(A) (alpha is composited on white).
Result buffer `layer`: RGBA of exactly the input size, black ink whose alpha is the
hatching; with `masks`, grey buffers `mask_hi`, `mask_mid`, `mask_sha`, `mask_shw`.

Models load when this module is imported (the daemon's start). A missing or corrupt
weights file does not stop the daemon: the model is recorded as unavailable with the
reason, `info` lists it so, and `hatch` answers with that reason.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import threading
import time
from collections.abc import Hashable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from daemon import device, onnx_cache, weights
from daemon.hatch.infer import (
    HatchInputError,
    HatchModel,
    HatchResult,
    Prepared,
    export_onnx,
    finish_canvas,
    infer_prepared,
    infer_working,
    prepare_canvas,
)
from daemon.imageio import to_gray_on_white
from daemon.models.hatch_nets import MASKS, TONES, VARIANTS
from daemon.ops import Job, Result, arg_bool, arg_float, arg_int, arg_str, image_buffer, register
from daemon.protocol import BadInput, TooLarge

log = logging.getLogger("dhi.hatch")

MAX_CANVAS_PIXELS = 16 * 1024 * 1024  # hatching memory grows with the canvas: 4096 x 4096
TEXTURE_BUFFERS = tuple(f"tex_{t}" for t in TONES)
MAX_TEXTURE_SIDE = 4096
THREADS = max(1, int(os.environ.get("DHI_HATCH_THREADS", "2")))  # the target laptop: 2 cores

# variant -> loaded model, or the reason it is unavailable
MODELS: dict[str, HatchModel | str] = {}


@functools.lru_cache(maxsize=64)
def gnomon_hint(azimuth: float, elevation: float, size: int) -> np.ndarray:
    """The illumination hint, cached: an artist tries a few lights over and over."""
    from daemon.hatch.gnomon import render_gnomon

    hint = render_gnomon(azimuth, elevation, size=size)
    hint.setflags(write=False)
    return hint


def weights_name(variant: str) -> str:
    return f"hatch_{variant}"


def load_models() -> dict[str, HatchModel | str]:
    """Load every shipped variant (DM always reported); record each one's status."""
    MODELS.clear()
    for variant in VARIANTS:
        name = weights_name(variant)
        has_files = any((weights.WEIGHTS_DIR / f"{name}{ext}").exists() for ext in (".pt", ".json"))
        if variant != "dm" and not has_files:
            continue  # SP/SE are reported only when shipped
        try:
            state, card = weights.load_state(name)
            model = HatchModel.from_state(state, card)
        except Exception as exc:  # noqa: BLE001 - any failure must leave the daemon running
            reason = str(exc) if isinstance(exc, weights.WeightsError) else f"{exc!r}"
            if not has_files:
                reason = (
                    f"no weights in {weights.WEIGHTS_DIR} ({name}.pt / {name}.json); "
                    "train them with `dhi train-hatch` (docs/hatching.md)"
                )
            MODELS[variant] = reason
            weights.record(weights.ModelStatus(name, variant, None, False, reason))
            log.warning("hatching model %s unavailable: %s", name, reason)
            continue
        MODELS[variant] = model
        log.info("hatching model %s loaded", name)
        weights.record(weights.ModelStatus(name, variant, card.get("sha256"), True, "", card=card))
    return MODELS


_BACKEND_PICKED: set[str] = set()
_BACKEND_LOCK = threading.Lock()


def onnx_path(name: str, card: dict[str, Any]) -> Path:
    # the graph version changes whenever the exported outputs do (v2: + "tones")
    return onnx_cache.cached_path(name, card.get("sha256"), "g2")


def pick_backend(model: HatchModel, name: str, wait: bool) -> None:
    """Move `model` to ONNX Runtime (faster than eager torch, and on a CPU with native bf16
    also faster than torch in bf16 end to end, since the network runs at its own 128² scale:
    benchmarks/bench_hatch.py), or to bf16 when DHI_HATCH_BACKEND=bf16. The ONNX copy is traced from
    the loaded fp16 weights once and cached by their sha256 (daemon/onnx_cache.py). In the
    daemon the first request starts the export in the background while torch serves;
    in-process callers (`dhi hatch`) wait for it once."""
    with _BACKEND_LOCK:
        if name in _BACKEND_PICKED:
            return
        _BACKEND_PICKED.add(name)
    if device.is_cuda():  # ONNX Runtime here is the CPU build: eager torch, fp16, on the GPU
        model.backend_note = f"--device {device.current()}: torch in fp16"
        return
    wanted = onnx_cache.backend_wanted("DHI_HATCH_BACKEND", native_bf16_wins=False)
    if wanted == "bf16":
        model.use_cpu_bf16()
        model.backend_note = "DHI_HATCH_BACKEND=bf16: torch in bf16"
        return
    if wanted != "onnx":
        model.backend_note = "DHI_HATCH_BACKEND=torch or onnx/onnxruntime not installed"
        return
    path = onnx_path(name, model.card)

    def build() -> None:
        try:
            onnx_cache.ensure_exported(path, lambda tmp: export_onnx(model.gen, tmp, model.size))
            model.use_onnx(str(path), threads=THREADS)
            log.info("hatching model %s runs on ONNX Runtime (%s)", name, path)
        except Exception as exc:  # noqa: BLE001 - torch keeps serving
            model.backend_note = f"ONNX Runtime unavailable ({exc}); using torch"
            log.warning("hatching model %s: %s", name, model.backend_note)

    if wait or path.exists():
        build()
    else:
        threading.Thread(target=build, name=f"{name}-onnx", daemon=True).start()


# Without a `variant`, the best shipped model hatches: SP measured better than DM on every
# score (docs/hatching.md) and stays interactive; DM is the fallback that always ships.
PREFERRED_VARIANTS = ("sp", "dm")


def default_variant() -> str:
    """The variant a request without `variant` gets: the first of PREFERRED_VARIANTS loaded."""
    for v in PREFERRED_VARIANTS:
        if isinstance(MODELS.get(v), HatchModel):
            return v
    return PREFERRED_VARIANTS[-1]  # none loaded: DM's error says why


def get_model(variant: str) -> HatchModel:
    entry = MODELS.get(variant)
    if isinstance(entry, HatchModel):
        return entry
    if entry is None:
        shipped = sorted(v for v, m in MODELS.items() if isinstance(m, HatchModel))
        raise BadInput(
            f'hatching variant "{variant}" is not shipped with this daemon; available: {shipped}'
        )
    raise BadInput(f'hatching model "{variant}" is unavailable: {entry}')


def parse_angle(args: dict[str, Any], name: str) -> float:
    value = args.get(name)
    if value is None:
        raise BadInput(f'argument "{name}" is required: the light {name} in degrees')
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise BadInput(f'argument "{name}" must be a number of degrees, got {value!r}')
    if not math.isfinite(value):
        raise BadInput(f'argument "{name}" must be a finite number of degrees, got {value}')
    return float(value)


def parse_light(args: dict[str, Any]) -> tuple[float, float]:
    from daemon.hatch.light import check_angles

    az, el = parse_angle(args, "azimuth"), parse_angle(args, "elevation")
    try:
        return check_angles(az, el)
    except ValueError as exc:
        raise BadInput(str(exc)) from None


def texture_from_buffers(job: Job) -> np.ndarray:
    """The four tone buffers as a (4, H, W) uint8 set; all grey-able and the same size."""
    missing = [n for n in TEXTURE_BUFFERS if n not in job.buffers]
    if missing:
        raise BadInput(
            f"a texture sent as buffers needs all of {list(TEXTURE_BUFFERS)}; missing {missing}"
        )
    tones = [to_gray_on_white(np.asarray(image_buffer(job, n))) for n in TEXTURE_BUFFERS]
    shapes = {t.shape for t in tones}
    if len(shapes) != 1:
        raise BadInput(f"texture buffers must all be the same size, got {sorted(shapes)}")
    h, w = tones[0].shape
    if min(h, w) < 16 or max(h, w) > MAX_TEXTURE_SIDE:
        raise BadInput(f"texture buffers must be 16..{MAX_TEXTURE_SIDE} pixels a side, got {w}x{h}")
    return np.stack(tones)


def resolve_texture(job: Job) -> tuple[np.ndarray, str]:
    from daemon.hatch import tam

    sent = [n for n in TEXTURE_BUFFERS if n in job.buffers]
    if sent and "texture" in job.args:
        raise BadInput('give either a "texture" name or texture buffers, not both')
    if sent:
        return texture_from_buffers(job), "buffers"
    names = list(tam.TEXTURE_SETS)
    name = arg_str(job.args, "texture", names[0] if names else None, max_len=200)
    if name not in tam.TEXTURE_SETS:
        raise BadInput(f'unknown texture "{name}"; bundled texture sets: {names}')
    try:
        return bundled_texture_set(name), name
    except Exception as exc:  # noqa: BLE001 - a damaged bundled set is reported, not raised
        raise BadInput(f'texture set "{name}" cannot be loaded: {exc}') from None


def default_texture_set() -> np.ndarray:
    """The set a `hatch` request without `texture` gets: the catalogue's first."""
    from daemon.hatch import tam

    return bundled_texture_set(next(iter(tam.TEXTURE_SETS)))


@functools.lru_cache(maxsize=16)
def bundled_texture_set(name: str) -> np.ndarray:
    """A bundled set, decoded once: its four PNGs cost about a third of a 256² hatch.
    Read-only, since every request shares it (a failed load is not cached)."""
    from daemon.hatch import tam

    arr = np.asarray(tam.load_texture_set(name), np.uint8)
    arr.setflags(write=False)
    return arr


def canvas_limit(job: Job) -> int:
    limits = getattr(job.context, "limits", None)
    server_max = getattr(limits, "max_pixels", MAX_CANVAS_PIXELS)
    return min(server_max, MAX_CANVAS_PIXELS)


@dataclass
class HatchRequest:
    """A `hatch` job's checked arguments (everything but the canvas work)."""

    image: np.ndarray
    azimuth: float
    elevation: float
    variant: str
    seed: int
    resolution: int | None
    texture_scale: float | None
    keep_lines: bool
    want_masks: bool

    @property
    def model(self) -> HatchModel:
        return get_model(self.variant)


def parse_hatch(job: Job) -> HatchRequest:
    """Check a `hatch` job's buffer and arguments; BadInput/TooLarge name what is wrong.
    Cheap (no pixel work), so the daemon can run it at admission for the batch key."""
    image = image_buffer(job, "image")
    h, w = image.shape[:2]
    limit = canvas_limit(job)
    if h * w > limit:
        raise TooLarge(
            f"the canvas is {w}x{h} = {h * w} pixels, more than the hatching limit of "
            f"{limit} pixels; scale the drawing down or hatch a selection"
        )
    az, el = parse_light(job.args)
    variant = (
        arg_str(job.args, "variant", None, choices=VARIANTS)
        if job.args.get("variant") is not None
        else default_variant()
    )
    seed = arg_int(job.args, "seed", 0, 0, 2**31 - 1)
    resolution = job.args.get("resolution")
    if resolution is not None:
        resolution = arg_int(job.args, "resolution", None, 32, 2048)
    texture_scale = None
    if job.args.get("texture_scale") is not None:
        texture_scale = arg_float(job.args, "texture_scale", None, 0.05, 16.0)
    keep_lines = arg_bool(job.args, "keep_lines", False)
    want_masks = arg_bool(job.args, "masks", False)
    get_model(variant)  # an unavailable variant is answered now
    return HatchRequest(
        image, az, el, variant, seed, resolution, texture_scale, keep_lines, want_masks
    )


def prepare(job: Job, req: HatchRequest) -> tuple[Prepared | HatchResult, str]:
    """Steps 1-2 (framing) of one job; an empty canvas comes back already answered."""
    model = req.model
    pick_backend(model, weights_name(req.variant), wait=job.context is None)
    texture, tex_name = resolve_texture(job)
    job.progress(0.05, "preparing the canvas")
    grey = to_gray_on_white(np.asarray(req.image))
    az, el = round(req.azimuth, 3), round(req.elevation, 3)
    try:
        prep = prepare_canvas(
            model,
            grey,
            lambda size: gnomon_hint(az, el, size),
            texture,
            seed=req.seed,
            resolution=req.resolution,
            keep_lines=req.keep_lines,
            want_masks=req.want_masks,
            texture_scale=req.texture_scale,
        )
    except HatchInputError as exc:
        raise BadInput(str(exc)) from None
    return prep, tex_name


def finish(
    job: Job, req: HatchRequest, res: HatchResult, tex_name: str, t0: float, batch: int
) -> Result:
    h, w = req.image.shape[:2]
    buffers: list[tuple[str, np.ndarray]] = [("layer", res.layer)]
    for name in MASKS:
        if name in res.masks:
            buffers.append((f"mask_{name}", res.masks[name][:, :, None]))
    job.progress(1.0, "done")
    return Result(
        {
            "width": w,
            "height": h,
            "variant": req.variant,
            "azimuth": req.azimuth,
            "elevation": req.elevation,
            "texture": tex_name,
            "seed": req.seed,
            "backend": req.model.backend,
            **res.info,
            "batch": batch,
            "ms": round(1000 * (time.perf_counter() - t0), 1),
        },
        buffers,
    )


def hatch_batch_key(job: Job) -> Hashable:
    """Studio mode: jobs of one variant whose frame takes one forward pass at the same
    working size share a batch; tiled jobs (a `resolution` above the model's) run alone.
    Bad arguments raise here, so they are answered at admission."""
    req = parse_hatch(job)
    res = req.resolution or req.model.size
    if res > req.model.size:
        return ("tiled", job.id)
    return (req.variant, res)


def hatch_batch(jobs: list[Job]) -> list[Result | Exception]:
    """Several `hatch` jobs with one forward pass per compatible group (`infer_prepared`);
    each job's own seed drives its own noise, so each gets its unbatched result. A job that
    fails (bad input, cancelled) gets its own error; its batch-mates carry on."""
    t0 = time.perf_counter()
    out: list[Result | Exception | None] = [None] * len(jobs)
    pending: dict[int, list[tuple[int, HatchRequest, Prepared, str]]] = {}
    for i, job in enumerate(jobs):
        try:
            req = parse_hatch(job)
            prep, tex_name = prepare(job, req)
            if isinstance(prep, HatchResult):  # empty canvas: nothing to infer
                out[i] = finish(job, req, prep, tex_name, t0, 1)
            else:
                pending.setdefault(id(req.model), []).append((i, req, prep, tex_name))
        except Exception as exc:  # noqa: BLE001 - this job's error, not the batch's
            out[i] = exc
    for group in pending.values():
        model = group[0][1].model
        live = []
        for entry in group:
            try:
                jobs[entry[0]].progress(0.1, "hatching")
                live.append(entry)
            except Exception as exc:  # noqa: BLE001 - cancelled while the batch formed
                out[entry[0]] = exc
        if not live:
            continue
        results = infer_prepared(model, [e[2] for e in live])
        for (i, req, prep, tex_name), res in zip(live, results, strict=True):
            try:
                jobs[i].progress(0.9, "rendering")
                hatched = finish_canvas(model, prep, res)
                out[i] = finish(jobs[i], req, hatched, tex_name, t0, len(live))
            except HatchInputError as exc:
                out[i] = BadInput(str(exc))
            except Exception as exc:  # noqa: BLE001
                out[i] = exc
    return [r if r is not None else RuntimeError("no result") for r in out]


@register(
    "hatch",
    "complete a contour drawing with hatching and cast shadow for a light",
    isolate=True,
    batch=hatch_batch,
    batch_key=hatch_batch_key,
)
def hatch(job: Job) -> Result:
    t0 = time.perf_counter()
    req = parse_hatch(job)
    prep, tex_name = prepare(job, req)
    if isinstance(prep, HatchResult):
        return finish(job, req, prep, tex_name, t0, 1)
    model = req.model
    job.progress(0.1, "hatching")

    def progress(fraction: float, stage: str) -> None:
        job.progress(0.1 + 0.85 * fraction, stage)

    try:
        out = infer_working(
            model, prep.cnt, prep.ill, prep.tex, prep.seed, prep.tile, progress=progress
        )
        res = finish_canvas(model, prep, out)
    except HatchInputError as exc:
        raise BadInput(str(exc)) from None
    return finish(job, req, res, tex_name, t0, 1)


def _warm_up() -> None:
    """One small forward pass per loaded variant on the daemon's device (`dhi serve
    --device`): CUDA initialises its context and kernels before the first artist waits."""
    for model in MODELS.values():
        if isinstance(model, HatchModel):
            z = np.zeros((1, 1, model.size, model.size), np.float32)
            model.run(z, z, np.zeros((1, 4, model.size, model.size), np.float32), 0)


device.register_warmup("hatch", _warm_up)
load_models()
