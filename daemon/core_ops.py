"""The operations every daemon has: ping, info, cancel, and a `sleep` for testing clients."""

from __future__ import annotations

import time

from daemon import __version__
from daemon.ops import Job, Result, arg_float, arg_str, register
from daemon.protocol import PROTOCOL, BadInput


@register("ping", "the daemon's version and protocol number", inline=True)
def ping(job: Job) -> Result:
    return Result({"version": __version__, "protocol": PROTOCOL, "time": time.time()})


@register("info", "operations, loaded models and limits", inline=True)
def info(job: Job) -> Result:
    if job.context is None:
        raise BadInput("info needs a running daemon")
    return Result(job.context.describe())


@register("cancel", 'cancel a running job: {"target": id}', inline=True)
def cancel(job: Job) -> Result:
    target = arg_str(job.args, "target", max_len=128)
    if job.context is None or not job.context.cancel(job.client, target):
        raise BadInput(f'no running job with id "{target}" (it may have finished already)')
    return Result({"cancelled": target})


@register("sleep", 'wait "seconds" (at most 60) with progress; for testing clients and cancel')
def sleep(job: Job) -> Result:
    seconds = arg_float(job.args, "seconds", 1.0, 0.0, 60.0)
    steps = max(1, int(seconds / 0.05))
    for i in range(steps):
        job.progress(i / steps, "sleeping")
        if job.wait_cancelled(seconds / steps):
            job.check_cancelled()
    job.progress(1.0, "done")
    return Result({"slept": seconds})


# Inline, so that it measures the transport alone; `sleep 0` measures the worker-pool hop.
@register(
    "echo", "return the request's buffers and args unchanged; for measuring transport", inline=True
)
def echo(job: Job) -> Result:
    return Result({"args": job.args}, list(job.buffers.items()))
