"""Studio-mode operations: `stats`, and `bench_net`, a small fixed torch network that
exercises worker processes, batching and the device path end to end (tests, benchmarks).

`bench_net` is a real model op: a 4-layer CNN with weights drawn from a fixed seed, fed the
grey image plus a noise channel drawn from the request's own `seed` (one generator per
request, as the hatching generator's dropout noise), so a batched forward pass must give
every request exactly its unbatched result.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Hashable
from typing import Any

import numpy as np

from daemon import device
from daemon.imageio import to_gray_on_white
from daemon.ops import Job, Result, arg_float, arg_int, image_buffer, register
from daemon.protocol import BadInput

MAX_SIDE = 1024
WIDTH = 32  # channels of the hidden layers
WEIGHT_SEED = 20240607

_model: Any = None
_model_lock = threading.Lock()


@register("stats", "queue depths, jobs per op, latency percentiles, batches, workers, device", True)
def stats(job: Job) -> Result:
    if job.context is None or not hasattr(job.context, "stats"):
        raise BadInput("stats needs a running daemon (`dhi serve`)")
    return Result(job.context.stats())


def _build() -> Any:
    import torch
    from torch import nn

    gen = torch.Generator().manual_seed(WEIGHT_SEED)
    net = nn.Sequential(
        nn.Conv2d(2, WIDTH, 3, padding=1),
        nn.ReLU(),
        nn.Conv2d(WIDTH, WIDTH, 3, padding=1),
        nn.ReLU(),
        nn.Conv2d(WIDTH, WIDTH, 3, padding=1),
        nn.ReLU(),
        nn.Conv2d(WIDTH, 1, 3, padding=1),
        nn.Tanh(),
    )
    with torch.no_grad():
        for p in net.parameters():  # fixed weights, independent of torch's global RNG
            p.copy_(torch.randn(p.shape, generator=gen) * (0.5 / p[0].numel() ** 0.5))
    return device.prepare(net)


def model() -> Any:
    global _model
    with _model_lock:
        if _model is None:
            _model = _build()
        return _model


def _inputs(job: Job) -> tuple[np.ndarray, int]:
    image = image_buffer(job, "image")
    h, w = image.shape[:2]
    if max(h, w) > MAX_SIDE:
        raise BadInput(f'buffer "image" must be at most {MAX_SIDE} pixels a side, got {w}x{h}')
    seed = arg_int(job.args, "seed", 0, 0, 2**31 - 1)
    return image, seed


def _tensor(job: Job) -> Any:
    import torch

    image, seed = _inputs(job)
    grey = to_gray_on_white(np.asarray(image)).astype(np.float32) / 127.5 - 1.0
    noise = torch.randn((1, *grey.shape), generator=torch.Generator().manual_seed(seed))
    return torch.cat([torch.from_numpy(grey)[None], noise], 0)  # (2, H, W)


def _forward(batch: Any) -> np.ndarray:
    import torch

    with torch.inference_mode():
        x = batch.to(device=device.torch_device(), dtype=device.dtype())
        return model()(x).float().cpu().numpy()  # (B, 1, H, W)


def _hold(job: Job) -> None:
    """Wait `hold` seconds with progress: keeps a job in flight for fault tests."""
    seconds = arg_float(job.args, "hold", 0.0, 0.0, 30.0)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        job.progress(0.0, "holding")
        job.wait_cancelled(min(0.05, max(0.0, end - time.monotonic())))


def _result(job: Job, out: np.ndarray, batch: int) -> Result:
    """`out`: this job's (1, H, W) slice of the network's output."""
    response = np.ascontiguousarray(out[0][:, :, None], dtype=np.float32)
    info = {"device": device.current(), "batch": batch, "mean": float(response.mean())}
    return Result(info, [("response", response)])


def bench_net_key(job: Job) -> Hashable:
    """Same-size images stack into one batch; checked at admission, so errors come at once."""
    image, _ = _inputs(job)
    arg_float(job.args, "hold", 0.0, 0.0, 30.0)
    if job.args.get("hold"):
        return ("hold", job.id)  # a held job never shares a batch
    return image.shape[:2]


def bench_net_batch(jobs: list[Job]) -> list[Result]:
    import torch

    inputs = torch.stack([_tensor(j) for j in jobs])
    for j in jobs:
        j.progress(0.5, "forward pass")
    out = _forward(inputs)
    return [_result(j, out[i], len(jobs)) for i, j in enumerate(jobs)]


@register(
    "bench_net",
    'a fixed 4-layer CNN on buffer "image" {seed, hold}; for testing workers and batching',
    isolate=True,
    batch=bench_net_batch,
    batch_key=bench_net_key,
)
def bench_net(job: Job) -> Result:
    _hold(job)
    x = _tensor(job)
    job.progress(0.5, "forward pass")
    return _result(job, _forward(x[None])[0], 1)


def _warm() -> None:
    import torch

    _forward(torch.zeros((1, 2, 64, 64)))


device.register_warmup("bench_net", _warm)
