"""Daemon operation ``vectorise``: one image buffer in, the JSON graph (and masks) out.

Args (all optional): beta, tau, lam, i_max (Eqs 3.5-3.9), tolerance (stroke simplification,
px), invert (light ink on dark paper), level (divide out uneven paper lighting first,
true by default), masks (also return the masks as a float32 buffer),
naive (test all vertex pairs), segmenter ("auto" or "classical").
Progress: "segmenting", "vertices", "edges i/i_max", "strokes".

Studio mode: the op runs in the daemon's worker processes (model inference, `isolate`), its
net on the daemon's device (daemon/vector/segment.py: fp16 on CUDA), and concurrent requests
whose images pad to the same net input size are segmented in one forward pass
(`vectorise_batch`); the graph stage (vertices, edges, strokes) stays per request.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Any

import numpy as np

from daemon import device
from daemon.ops import Job, Result, arg_bool, arg_float, arg_int, arg_str, image_buffer, register
from daemon.protocol import BadInput, TooLarge
from daemon.vector.graph import (
    MAX_PIXELS,
    VectoriseError,
    VectorParams,
    WorkingPage,
    default_segmenter,
    page_window,
    segmenter_stride,
    vectorise,
    working_page,
)
from daemon.vector.segment import check_weights

log = logging.getLogger("dhi.vector.ops")


def params_from_args(args: dict) -> VectorParams:
    return VectorParams(
        beta=arg_float(args, "beta", 1.8, 0.5, 20.0),
        tau=arg_float(args, "tau", 0.35, 0.0, 1.0),
        lam=arg_float(args, "lam", 0.05, 0.0, 1.0),
        i_max=arg_int(args, "i_max", 10, 0, 100),
        tolerance=arg_float(args, "tolerance", 0.0, 0.0, 100.0),
        naive=arg_bool(args, "naive", False),
        level=arg_bool(args, "level", True),
    )


@dataclass
class VectoriseRequest:
    """A `vectorise` job's checked arguments."""

    image: np.ndarray
    params: VectorParams
    invert: bool
    want_masks: bool
    segmenter: str  # "auto" or "classical"


def parse_vectorise(job: Job) -> VectoriseRequest:
    """Check a job's arguments and buffer; BadInput/TooLarge name what is wrong. Cheap (no
    pixel work), so the daemon runs it at admission to compute the batch key."""
    params = params_from_args(job.args)
    invert = arg_bool(job.args, "invert", False)
    want_masks = arg_bool(job.args, "masks", False)
    segmenter = arg_str(job.args, "segmenter", "auto", choices=("auto", "classical"))
    image = image_buffer(job, "image")
    h, w = image.shape[:2]
    if h * w > MAX_PIXELS:
        raise TooLarge(
            f"the image is {w}x{h} px, above the vectoriser's limit of {MAX_PIXELS} pixels "
            "(4096x4096); scale it down first"
        )
    return VectoriseRequest(image, params, invert, want_masks, segmenter)


class Segmented:
    """One batched request's net output, handed to its own graph stage as its segmenter:
    `predict` returns the probabilities the batch computed for exactly this image."""

    def __init__(self, net: Any, gray: np.ndarray, probs: np.ndarray) -> None:
        self.net, self.gray, self.probs = net, gray, probs
        self.name = getattr(net, "name", "seg")
        self.vertex_threshold = getattr(net, "vertex_threshold", None)

    def predict(self, gray: np.ndarray) -> np.ndarray:
        if gray.shape == self.gray.shape and np.array_equal(gray, self.gray):
            return self.probs
        return self.net.predict(gray)  # not the image the batch saw: segment it afresh


def run_request(
    job: Job,
    req: VectoriseRequest,
    segmenter: Any,
    batch: int = 1,
    seg_s: float = 0.0,
    page: WorkingPage | None = None,
) -> Result:
    """The graph stage of one request (and its segmentation, unless `segmenter` carries the
    batch's output); `seg_s` is the batch's forward pass, counted in this request's timings."""
    try:
        graph = vectorise(req.image, req.params, segmenter, req.invert, job.progress, page)
    except VectoriseError as exc:
        raise BadInput(str(exc)) from None
    timings = dict(graph.timings)
    if seg_s:
        timings["segmenting"] = timings.get("segmenting", 0.0) + seg_s
        timings["total"] = timings.get("total", 0.0) + seg_s
    result = graph.to_json()
    net = default_segmenter() if graph.segmenter != "classical" else None
    result["info"] = {
        "pen_width": round(graph.pen_width, 3),
        "scale": round(graph.scale, 4),
        "segmenter": graph.segmenter,
        "backend": getattr(net, "backend", "classical"),
        "batch": batch,
        "iterations": graph.iterations,
        "candidates": graph.candidates,
        "warnings": graph.warnings,
        "timings_ms": {k: round(v * 1000, 2) for k, v in timings.items()},
    }
    buffers = []
    if req.want_masks:
        buffers.append(("masks", np.ascontiguousarray(graph.masks.transpose(1, 2, 0), np.float32)))
    return Result(result, buffers)


def vectorise_batch_key(job: Job) -> Hashable | None:
    """Jobs that the shipped net segments at the same padded input size share a forward
    pass; classical ones and tiled ones (a side above the net's tile) run alone (None).
    Bad arguments raise here, so they are answered at admission."""
    from daemon.vector.segment import padded_shape_for

    req = parse_vectorise(job)
    if req.segmenter == "classical":
        return None
    shape = padded_shape_for(*req.image.shape[:2])
    return None if shape is None else ("seg", *shape)


def vectorise_batch(jobs: list[Job]) -> list[Result | Exception]:
    """Several `vectorise` jobs: each is checked and converted to grey on its own, the net
    segments all of them in one forward pass (`Segmenter.predict_batch`), then each runs
    its own graph stage. A job that fails (bad input, cancelled) gets its own error and its
    batch-mates carry on; if the forward pass itself fails, the daemon reruns the jobs
    one by one (daemon/workers.py `execute`)."""
    out: list[Result | Exception | None] = [None] * len(jobs)
    net = default_segmenter()
    pending: list[tuple[int, VectoriseRequest, WorkingPage]] = []
    for i, job in enumerate(jobs):
        try:
            req = parse_vectorise(job)
            if req.segmenter == "classical" or net is None:
                out[i] = run_request(job, req, req.segmenter)
                continue
            # A blank page or a photo is refused before the net runs; a thick pen's page is
            # segmented at the scale its graph stage reads it (once, not twice).
            page = working_page(req.image, req.params, req.invert, segmenter_stride(net))
            job.progress(0.05, "segmenting")
            pending.append((i, req, page))
        except VectoriseError as exc:
            out[i] = BadInput(str(exc))
        except Exception as exc:  # noqa: BLE001 - this job's error, not the batch's
            out[i] = exc
    if pending:
        t0 = time.perf_counter()
        probs = net.predict_batch([page_window(page)[0] for _, _, page in pending])
        seg_s = time.perf_counter() - t0
        for (i, req, page), p in zip(pending, probs, strict=True):
            try:
                seg = Segmented(net, page_window(page)[0], p)
                out[i] = run_request(jobs[i], req, seg, len(pending), seg_s, page)
            except Exception as exc:  # noqa: BLE001
                out[i] = exc
    return [r if r is not None else RuntimeError("no result") for r in out]


@register(
    "vectorise",
    "line drawing -> planar graph and strokes (JSON), optional masks",
    isolate=True,
    batch=vectorise_batch,
    batch_key=vectorise_batch_key,
)
def vectorise_op(job: Job) -> Result:
    req = parse_vectorise(job)
    return run_request(job, req, req.segmenter)


def _warm_up() -> None:
    """On CUDA: load the net, move it to the GPU in fp16 and run it once, so the first
    artist does not pay for CUDA's start. On the CPU nothing: the net still loads on the
    first `vectorise` (2-3 s, mostly importing ONNX Runtime), so a worker that never
    vectorises never pays for it."""
    if not device.is_cuda():
        return
    net = default_segmenter()
    if net is not None:
        net.warm_up()


device.register_warmup("seg", _warm_up)
check_weights()  # the daemon loads the shipped weights at start: `info` lists them
