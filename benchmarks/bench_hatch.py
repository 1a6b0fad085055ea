"""Hatching speed on this CPU: DM against pix2pix's unet_256, eager fp32 against ONNX Runtime
and against bfloat16, and the daemon's pipeline at 256², 512² and 1024², all in one run.

    .venv/bin/python benchmarks/bench_hatch.py [--threads 2] [--repeats 15]

The baseline is pix2pix's `unet_256` (ngf 64, 8 downsamplings, 54.4M parameters, what
the SHAD3S code trains), randomly initialised: weights do not change the cost. DM is the
shipped model (daemon/weights/hatch_dm.*) when present, else the same architecture at
random. Times are medians of wall-clock milliseconds per 256x256 image, batch 1.
"""

from __future__ import annotations

import argparse
import copy
import itertools
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from daemon import device  # noqa: E402
from daemon.hatch.gnomon import render_gnomon  # noqa: E402
from daemon.hatch.infer import HatchModel, clear_texture_cache, hatch_canvas  # noqa: E402
from daemon.models.hatch_nets import (  # noqa: E402
    HatchNetConfig,
    build_generator,
    count_parameters,
)


def median_ms(fn: Callable[[], object], repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(1000 * (time.perf_counter() - t0))
    return statistics.median(times)


def shipped(name: str) -> HatchModel | None:
    from daemon.weights import WeightsError, load_state

    try:
        state, card = load_state(name)
    except WeightsError:
        return None
    return HatchModel.from_state(state, card)


def shipped_dm() -> tuple[HatchModel, str]:
    dm = shipped("hatch_dm")
    if dm is not None:
        return dm, "shipped hatch_dm"
    cfg = HatchNetConfig(variant="dm", ngf=16, depth=7)
    card = {"net": cfg.as_dict(), "input_size": 256}
    return HatchModel(build_generator(cfg), cfg, card), "DM architecture, random init"


def backends(model: HatchModel, threads: int) -> dict[str, HatchModel]:
    """The same weights as eager fp32, bf16 channels-last and (when installed) ONNX Runtime."""
    out = {"eager": model}
    bf16 = HatchModel(copy.deepcopy(model.gen), model.cfg, model.card)
    bf16.use_cpu_bf16()
    out["bf16"] = bf16
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError as exc:
        print(f"(ONNX Runtime or onnx not installed: {exc}; eager and bf16 only)")
        return out
    from daemon.hatch.infer import export_onnx

    with tempfile.TemporaryDirectory() as tmp:
        path = export_onnx(model.gen, Path(tmp) / "net.onnx")
        ort = HatchModel(model.gen, model.cfg, model.card)
        ort.use_onnx(str(path), threads=threads)  # the session holds the graph: tmp may go
    out["ONNX Runtime"] = ort
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=15)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    dm, dm_what = shipped_dm()
    p2p_cfg = HatchNetConfig(variant="dm", ngf=64, depth=8, dropout=0.2)
    p2p = HatchModel(build_generator(p2p_cfg), p2p_cfg, {"net": p2p_cfg.as_dict()})
    x = np.ones((1, 1, 256, 256), np.float32)
    x[:, :, 96:160, 96:160] = -1
    t = np.ones((1, 4, 256, 256), np.float32)

    rows: list[tuple[str, str, float]] = []
    with torch.no_grad():
        p2p_ms = median_ms(lambda: p2p.run(x, x, t, None), max(5, args.repeats // 2))
        dm_ms = median_ms(lambda: dm.run(x, x, t, None), args.repeats)
    rows.append(
        (f"pix2pix unet_256 ngf64 ({count_parameters(p2p.gen) / 1e6:.1f}M), eager", "256²", p2p_ms)
    )
    rows.append(
        (f"DM ngf{dm.cfg.ngf} ({count_parameters(dm.gen) / 1e6:.1f}M), eager", "256²", dm_ms)
    )

    dm_b = backends(dm, args.threads)
    dm_bf16, dm_ort = dm_b["bf16"], dm_b.get("ONNX Runtime")
    bf16_ms = median_ms(lambda: dm_bf16.run(x, x, t, None), args.repeats)
    native = "native" if device.cpu_bf16_native() else "emulated: no AMX / AVX-512 BF16"
    rows.append((f"DM, torch bf16 channels-last ({native})", "256²", bf16_ms))
    ort_ms = None
    if dm_ort is not None:
        ort_ms = median_ms(lambda: dm_ort.run(x, x, t, None), args.repeats)
        rows.append(("DM, ONNX Runtime", "256²", ort_ms))
    e2e = end_to_end([(f"DM, {k}", m) for k, m in dm_b.items()], args.repeats)

    # SP: two U-Nets (masks, then sketch), so it costs about twice DM; shipped when trained.
    sp = shipped("hatch_sp")
    sp_rows: list[tuple[str, float]] = []
    if sp is not None:
        sp_b = backends(sp, args.threads)
        for backend, model in sp_b.items():
            ms = median_ms(lambda model=model: model.run(x, x, t, None), args.repeats)
            sp_rows.append((backend, ms))
            rows.append((f"SP ({count_parameters(sp.gen) / 1e6:.1f}M), {backend}", "256²", ms))
        e2e |= end_to_end([(f"SP, {k}", m) for k, m in sp_b.items()], args.repeats)

    print(f"hatching benchmark: {args.threads} torch/ORT threads, DM = {dm_what}\n")
    print(f"| {'network':<44} | size | median ms | vs pix2pix |")
    print(f"|{'-' * 46}|------|-----------|------------|")
    for name, size, ms in rows:
        print(f"| {name:<44} | {size} | {ms:9.1f} | {p2p_ms / ms:9.1f}x |")
    if ort_ms is not None:
        print(f"\nONNX Runtime vs eager torch for DM: {dm_ms / ort_ms:.2f}x faster")
        print(f"torch bf16 vs ONNX Runtime (fp32) for DM: {ort_ms / bf16_ms:.2f}x faster")
    if sp_rows:
        best_sp = min(sp_rows, key=lambda r: r[1])
        best_dm = min(bf16_ms, ort_ms if ort_ms is not None else dm_ms)
        print(
            f"SP at its fastest ({best_sp[0]}, {best_sp[1]:.1f} ms) vs DM at its fastest "
            f"({best_dm:.1f} ms): {best_sp[1] / best_dm:.2f}x the time"
        )
    print("\nend to end (`hatch` pipeline: framing, gnomon, texture, network, map back):")
    print(f"| {'canvas':<10} | {'model, backend':<20} | median ms |")
    print(f"|{'-' * 12}|{'-' * 22}|-----------|")
    for (size, backend), ms in sorted(e2e.items(), key=lambda kv: int(kv[0][0][:-1])):
        print(f"| {size:<10} | {backend:<20} | {ms:9.1f} |")
    rss = daemon_peak_rss()
    if rss is not None:
        print(f"\ndaemon peak RSS after 3 hatch calls on a 1024² canvas: {rss:.0f} MB")
    return 0


def daemon_peak_rss(side: int = 1024, calls: int = 3) -> float | None:
    """Peak resident memory (MB) of a real `dhi serve` after `hatch` calls on a side² canvas."""
    import os
    import socket
    import subprocess

    from daemon.client import Client

    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    endpoint = f"tcp://127.0.0.1:{port}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "daemon.cli", "serve", "--bind", endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=ROOT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if "listening on" in line:
                break
        canvas = np.full((side, side, 1), 255, np.uint8)
        cv2.circle(canvas, (side // 2, side // 2), side // 4, 0, 3)
        with Client(endpoint, timeout=120) as c:
            for i in range(calls):
                c.call(
                    "hatch", {"azimuth": 45.0 * i, "elevation": 40.0}, buffers=[("image", canvas)]
                )
        status = Path(f"/proc/{proc.pid}/status").read_text()
        kb = int(next(x for x in status.splitlines() if x.startswith("VmHWM")).split()[1])
        return kb / 1024
    except Exception as exc:  # noqa: BLE001 - report, do not fail the benchmark
        print(f"(daemon RSS not measured: {exc})")
        return None
    finally:
        proc.terminate()
        proc.wait(15)


def end_to_end(models: list[tuple[str, HatchModel]], repeats: int) -> dict:
    """The `hatch` op's pipeline as the daemon runs it (its default bundled texture set), the
    same drawing re-hatched under a new light each call: the gnomon is rendered every time
    (the op caches it per light), the texture set's rescaled copy is reused. "cold" rows also
    forget that copy each call, as the first request on a new drawing size pays it."""
    from daemon.hatch.ops import default_texture_set

    tex = default_texture_set()  # read-only, as the daemon holds it
    out = {}
    for side in (256, 512, 1024):
        canvas = np.full((side, side), 255, np.uint8)
        cv2.rectangle(canvas, (side // 3, side // 3), (2 * side // 3, 2 * side // 3), 0, 2)
        cv2.circle(canvas, (side // 2, side // 3), side // 8, 0, 2)
        for backend, model in models:
            lights = itertools.count()

            def run(model: HatchModel = model, canvas: np.ndarray = canvas, lights=lights) -> None:
                az = float(next(lights) % 360)
                hatch_canvas(model, canvas, lambda s: render_gnomon(az, 40, s), tex, seed=1)

            def cold(model: HatchModel = model, canvas: np.ndarray = canvas) -> None:
                clear_texture_cache()
                run(model, canvas)

            out[(f"{side}²", backend)] = median_ms(run, max(5, repeats // 2))
            if side == 256:
                out[(f"{side}²", f"{backend}, cold")] = median_ms(cold, max(5, repeats // 2))
    return out


if __name__ == "__main__":
    sys.exit(main())
