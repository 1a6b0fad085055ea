"""Daemon operation ``vectorise``: one image buffer in, the JSON graph (and masks) out.

Args (all optional): beta, tau, lam, i_max (Eqs 3.5-3.9), tolerance (stroke simplification,
px), invert (light ink on dark paper), masks (also return the masks as a float32 buffer),
naive (test all vertex pairs), segmenter ("auto" or "classical").
Progress: "segmenting", "vertices", "edges i/i_max", "strokes".
"""

from __future__ import annotations

import logging

import numpy as np

from daemon.ops import Job, Result, arg_bool, arg_float, arg_int, arg_str, image_buffer, register
from daemon.protocol import BadInput, TooLarge
from daemon.vector.graph import MAX_PIXELS, VectoriseError, VectorParams, vectorise

log = logging.getLogger("dhi.vector.ops")


def params_from_args(args: dict) -> VectorParams:
    return VectorParams(
        beta=arg_float(args, "beta", 1.8, 0.5, 20.0),
        tau=arg_float(args, "tau", 0.35, 0.0, 1.0),
        lam=arg_float(args, "lam", 0.05, 0.0, 1.0),
        i_max=arg_int(args, "i_max", 10, 0, 100),
        tolerance=arg_float(args, "tolerance", 0.0, 0.0, 100.0),
        naive=arg_bool(args, "naive", False),
    )


@register("vectorise", "line drawing -> planar graph and strokes (JSON), optional masks")
def vectorise_op(job: Job) -> Result:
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
    try:
        graph = vectorise(image, params, segmenter, invert, job.progress)
    except VectoriseError as exc:
        raise BadInput(str(exc)) from None
    result = graph.to_json()
    result["info"] = {
        "pen_width": round(graph.pen_width, 3),
        "segmenter": graph.segmenter,
        "iterations": graph.iterations,
        "candidates": graph.candidates,
        "warnings": graph.warnings,
        "timings_ms": {k: round(v * 1000, 2) for k, v in graph.timings.items()},
    }
    buffers = []
    if want_masks:
        buffers.append(("masks", np.ascontiguousarray(graph.masks.transpose(1, 2, 0), np.float32)))
    return Result(result, buffers)
