"""One segmentation training step (forward, MWX loss, backward, Adam) in fp32 and under
bf16 autocast (`run.amp = "bf16"` in a train-seg config), interleaved in the same run.

    .venv/bin/python benchmarks/bench_train_step.py [--threads 2] [--rounds 3] [--steps 6]

The net is the shipped Net (7 3 4 3), base width 8, on a batch of 8 crops of 128²: the
CPU configs' batch. Each round times both precisions back to back and the table gives the
best round of each, and their ratio; the data loader's share of a real step is not in it.
"""

from __future__ import annotations

import argparse
import time

import torch

from daemon import device
from daemon.models.seg_unet import NetSpec, SegUNet
from training.seg.losses import seg_loss


def time_steps(model: SegUNet, amp: bool, steps: int, batch: int, crop: int) -> float:
    """Mean ms per step after two warm-up steps (fixed random data)."""
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(batch, 1, crop, crop, generator=gen)
    y = torch.randint(0, 3, (batch, crop, crop), generator=gen)
    omega = torch.tensor([1.0, 2.0, 10.0])
    optim = torch.optim.Adam(model.parameters(), 3e-4)

    def step() -> None:
        with torch.autocast("cpu", torch.bfloat16, enabled=amp):
            logits = model(x)
        loss = seg_loss("mwx", logits.float(), y, omega)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()

    for _ in range(2):
        step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return (time.perf_counter() - t0) / steps * 1000


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--crop", type=int, default=128)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    spec = NetSpec(k1=7, k2=3, d=4, r=3, width=8, max_width=64, padded=True)
    best = {"fp32": float("inf"), "bf16": float("inf")}
    for _ in range(args.rounds):
        for name in best:
            torch.manual_seed(0)
            model = SegUNet(spec).train()
            ms = time_steps(model, name == "bf16", args.steps, args.batch, args.crop)
            best[name] = min(best[name], ms)
    print(
        f"train step, Net {spec.name}, batch {args.batch} x {args.crop}², "
        f"{args.threads} threads, bf16 in hardware: {device.cpu_bf16_native()}"
    )
    print("| precision | ms per step (best round) | vs fp32 |")
    print("|---|---|---|")
    for name, ms in best.items():
        print(f"| {name} | {ms:.0f} | {ms / best['fp32']:.2f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
