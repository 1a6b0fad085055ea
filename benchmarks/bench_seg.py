"""Segmentation inference time at 256², 512² and 1024² on CPU, shipped net vs a vanilla U-Net.

    .venv/bin/python benchmarks/bench_seg.py [--threads 2] [--reps 3]

Both nets run through the same Segmenter path (BatchNorm folded, padding to the
net's multiple, softmax, crop back); the baseline is the vanilla U-Net of Table
3.1, (3 3 4 2) padded, at the same depth and base width as the shipped net, both
on eager torch. The shipped net also runs on ONNX Runtime in fp32 and on eager torch in
bfloat16, channels-last: the daemon takes bf16 where the CPU has it natively (AMX or
AVX-512 BF16), else ONNX Runtime (daemon/onnx_cache.py `backend_wanted`).
Target: <= 40 ms at 512² on 2 cores. The numbers are the best of --reps runs,
since the machine is shared and the minimum is the least disturbed measurement.
"""

from __future__ import annotations

import argparse
import copy
import os
import time

import numpy as np
import torch

from daemon import device
from daemon.models.seg_unet import NetSpec, SegUNet, count_parameters, fuse_batchnorm, vanilla_spec
from daemon.vector.segment import Segmenter


def segmenter_for(spec: NetSpec) -> Segmenter:
    model = fuse_batchnorm(SegUNet(spec).eval())
    return Segmenter(model=model, spec=spec, card={}, name=spec.name)


def best_ms(seg: Segmenter, gray: np.ndarray, reps: int) -> float:
    seg.predict(gray)  # warm-up: oneDNN builds its kernels for this shape
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        seg.predict(gray)
        times.append(time.perf_counter() - t)
    return 1000 * min(times)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--sizes", default="256,512,1024")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    try:
        shipped = Segmenter.load("seg")
        label = f"shipped {shipped.spec.name}"
    except Exception as exc:  # noqa: BLE001 - no weights yet: time the default architecture
        print(f"(shipped weights not loadable: {exc}; timing the default architecture)")
        shipped = segmenter_for(NetSpec())
        label = f"default {shipped.spec.name}"
    spec = shipped.spec
    base = segmenter_for(vanilla_spec(width=spec.width, d=spec.d))
    rng = np.random.default_rng(0)
    if shipped.session is None:
        shipped.to_device("cpu", torch.float32)
        os.environ["DHI_SEG_BACKEND"] = "onnx"
        shipped.pick_backend()
    session = shipped.session
    low = Segmenter(model=copy.deepcopy(shipped.model), spec=spec, card={}, name="bf16")
    low.to_device("cpu", torch.bfloat16)
    native = "native" if device.cpu_bf16_native() else "emulated (no AMX / AVX-512 BF16)"
    print(
        f"threads={args.threads}, best of {args.reps}; ONNX Runtime: {shipped.backend}; "
        f"bf16 on this CPU: {native}"
    )
    print(
        f"{'size':>6} | {label + ' torch ms':>30} | {'ORT ms':>7} | {'bf16 ms':>7} | "
        f"{'ORT/torch':>9} | {'bf16/ORT':>8} | {'vanilla ' + base.spec.name + ' ms':>26} | "
        "shipped/vanilla (torch)"
    )
    print("-" * 134)
    for n in (int(s) for s in args.sizes.split(",")):
        gray = rng.integers(200, 256, (n, n), dtype=np.uint8)
        shipped.session = None
        a = best_ms(shipped, gray, args.reps)
        shipped.session = session
        o = best_ms(shipped, gray, args.reps) if session is not None else float("nan")
        h = best_ms(low, gray, args.reps)
        b = best_ms(base, gray, args.reps)
        print(
            f"{n:>5}² | {a:>30.1f} | {o:>7.1f} | {h:>7.1f} | {o / a:>8.2f}x | {h / o:>7.2f}x | "
            f"{b:>26.1f} | {a / b:5.2f}x"
        )
    print(
        f"parameters: {count_parameters(shipped.model):,} vs {count_parameters(base.model):,}; "
        "target: <= 40 ms at 512² on 2 cores"
    )


if __name__ == "__main__":
    main()
