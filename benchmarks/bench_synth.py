"""SHAD3S synthesis throughput: samples per second per core, by stage, for 1, 3 and 6 solids.

    .venv/bin/python benchmarks/bench_synth.py [--size 256] [--scenes 2] [--poses 4]

One Blender worker (one render thread) is one core. Each row renders `scenes x poses`
samples with exactly N solids (no symmetric pairs) and reports the wall-clock rate and the
mean seconds per sample of each stage: scene build (primitives), exact booleans, Cycles +
Freestyle render (per pose), host post-processing (EXR -> masks, TAM, PNG, manifest).
The baseline is the issue's target of 1 sample/s/core; the `vs 1 solid` column compares
with the first row. Blender start-up is included (it is paid once per worker). On a shared
machine the wall rate understates a core's speed, so the table also gives the rate per CPU
second actually used (this process and its Blender children, from getrusage).
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from daemon.hatch.tam import TEXTURE_SETS  # noqa: E402
from training.hatch_data.blender import BlenderError, find_blender  # noqa: E402
from training.hatch_data.synth import SynthConfig, run, stage_summary  # noqa: E402

TARGET = 1.0  # samples / s / core (the target)


def _cpu() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--poses", type=int, default=4)
    ap.add_argument("--solids", default="1,3,6")
    args = ap.parse_args()
    try:
        blender = find_blender()
    except BlenderError as exc:
        print(f"bench_synth: {exc}", file=sys.stderr)
        return 1
    print(
        f"Blender {'.'.join(map(str, blender.version))}, {args.size}², {args.scenes} scenes x {args.poses} poses "
        f"per row, 1 worker; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    )
    header = (
        f"{'solids':>6} {'samples':>7} {'wall s':>7} {'samples/s':>9} {'per cpu-s':>9} "
        f"{'vs target':>9} {'vs 1 solid':>10} {'build':>7} {'boolean':>7} {'render':>7} {'post':>7}"
    )
    print(header)
    print("-" * len(header))
    first = None
    for n in (int(x) for x in args.solids.split(",")):
        with tempfile.TemporaryDirectory(prefix="bench-synth-") as tmp:
            cfg = SynthConfig(
                out=Path(tmp),
                subsets=[n],
                scenes=args.scenes,
                poses=args.poses,
                size=args.size,
                textures=list(TEXTURE_SETS),
                grammar={"exact_leaves": n, "symmetry_rate": 0.0},
                seed=n,
            )
            t0 = time.perf_counter()
            c0 = _cpu()
            res = run(cfg, blender)
            wall = time.perf_counter() - t0
            cpu = _cpu() - c0
        samples = res["written"]
        rate = samples / wall
        per_cpu = samples / max(cpu, 1e-9)
        first = first or per_cpu
        st = stage_summary(res["timings"])
        print(
            f"{n:>6} {samples:>7} {wall:>7.1f} {rate:>9.2f} {per_cpu:>9.2f} {per_cpu / TARGET:>8.2f}x "
            f"{per_cpu / first:>9.2f}x {st['build_s']:>7.3f} {st['boolean_s']:>7.3f} "
            f"{st['render_s']:>7.3f} {st['post_s']:>7.3f}"
        )
    print(
        "per cpu-s: samples per CPU second used (the per-core rate); the vs columns use it.\n"
        "stages: mean wall seconds per sample (build and booleans are per scene, spread over its poses)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
