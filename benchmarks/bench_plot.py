"""Plotting benchmarks: stroke ordering against vpype and LKH, streaming against send-response.

    .venv/bin/python benchmarks/bench_plot.py            # ~1-2 minutes
    .venv/bin/python benchmarks/bench_plot.py --quick    # smaller, for a smoke run

1. Ordering.  The same sketch-like stroke sets (random walks of 2-11 points in a 64 mm box,
   50/200/1000 strokes), the vectoriser's strokes for samples/lines/*.png (classical
   segmenter, tiled) and the bundled house graph (samples/plot/house.graph.json, strokes from
   graph_to_strokes) are ordered by
   vpype ``linesort`` (greedy), ``linesort --two-opt``, LKH-3 (elkai, exact 2n+1-node
   formulation, where it runs in reasonable time) and DHI (greedy + 2-opt/Or-opt + ILS).
   Pen-up length is measured the same way for all: from home (0, 0) through every stroke and
   back, so vpype's figure here is larger than its own ``stat`` (which skips the home legs).
   DHI "full" also merges, dedupes and bridges gaps, which changes the stroke count.
2. Streaming.  Short-segment G-code streamed to the GRBL emulator at 115200 baud (10 bits a
   byte, instant motion) with character counting and with send-response; throughput as a
   share of the serial line rate.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from daemon.plot.optimise import OptimiseOptions, optimise_strokes, order_strokes, pen_up_length  # noqa: E402
from daemon.plot.readers import read_path  # noqa: E402

HOME = np.zeros(2)


def sketch(n: int, seed: int, box: float = 64.0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        k = int(rng.integers(2, 12))
        p0 = rng.random(2) * box
        steps = rng.normal(0, 1.5, (k - 1, 2))
        out.append(np.clip(np.vstack([p0, p0 + np.cumsum(steps, 0)]), 0, box))
    return out


def vpype_order(strokes: list[np.ndarray], two_opt: bool) -> tuple[list[np.ndarray], float]:
    import vpype
    import vpype_cli

    doc = vpype.Document()
    doc.add(vpype.LineCollection([s[:, 0] + 1j * s[:, 1] for s in strokes]), 1)
    t0 = time.perf_counter()
    out = vpype_cli.execute("linesort --two-opt" if two_opt else "linesort", doc)
    dt = time.perf_counter() - t0
    return [np.column_stack([ln.real, ln.imag]) for ln in out.layers[1]], dt


def vectoriser_set() -> list[np.ndarray]:
    """The vectoriser's strokes for samples/lines/*.png (classical segmenter), tiled 3 x 2."""
    try:
        from daemon.imageio import load_image
        from daemon.vector.graph import vectorise
    except ImportError as exc:
        print(f"(no vectoriser outputs: {exc})")
        return []
    out: list[np.ndarray] = []
    for i, path in enumerate(sorted((ROOT / "samples" / "lines").glob("*.png"))[:6]):
        g = vectorise(load_image(path), segmenter="classical")
        k = 30.0 / max(g.width, g.height)
        dx, dy = 32.0 * (i % 3), 32.0 * (i // 3)
        out += [np.asarray(st, float) * k + (dx, dy) for st in g.strokes if len(st) >= 2]
    return out


def timed(fn, *args, **kw):
    t0 = time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t0


def bench_order(sizes: list[int], lkh_max: int, seeds: int) -> None:
    try:
        import vpype  # noqa: F401

        have_vpype = True
    except ImportError:
        have_vpype = False
    try:
        import elkai  # noqa: F401

        have_lkh = True
    except ImportError:
        have_lkh = False
    sets: list[tuple[str, list[np.ndarray]]] = []
    for n in sizes:
        for seed in range(seeds):
            sets.append((f"sketch {n} #{seed}", sketch(n, seed)))
    vec = vectoriser_set()
    if vec:
        sets.append((f"vectorised ({len(vec)})", vec))
    house = read_path(ROOT / "samples" / "plot" / "house.graph.json")
    sets.append(
        (f"house graph ({house.stroke_count})", [s * 64 / house.width for s in house.strokes()])
    )

    print(
        "\n== stroke ordering: pen-up mm incl. home legs (ratio vs vpype greedy | vs LKH), seconds"
    )
    head = f"{'set':<22}{'input':>8}{'vp greedy':>11}{'vp 2opt':>18}{'LKH':>16}{'DHI order':>24}{'DHI full':>22}"
    print(head)
    print("-" * len(head))
    agg: dict[str, list[float]] = {}
    for name, strokes in sets:
        n = len(strokes)
        base = pen_up_length(strokes, HOME)
        row = f"{name:<22}{base:8.0f}"
        vg = v2 = lk = None
        if have_vpype:
            g, tg = vpype_order(strokes, False)
            t, tt = vpype_order(strokes, True)
            vg, v2 = pen_up_length(g, HOME), pen_up_length(t, HOME)
            row += f"{vg:7.0f} {tg:4.2f}" + f"{v2:7.0f} ({v2 / vg:4.2f}) {tt:4.2f}"
        else:
            row += f"{'n/a':>11}{'n/a':>18}"
        if have_lkh and n <= lkh_max:
            lko, tl = timed(order_strokes, strokes, HOME, "lkh")
            lk = pen_up_length(lko, HOME)
            row += f"{lk:7.0f} ({lk / vg if vg else 0:4.2f}) {tl:4.1f}"
        else:
            row += f"{'skipped':>16}"
        ours, to = timed(order_strokes, strokes, HOME, "2opt", time_limit=0.5)
        d = pen_up_length(ours, HOME)
        rv = f"{d / vg:4.2f}" if vg else " n/a"
        rl = f"{d / lk:4.2f}" if lk else " n/a"
        row += f"{d:7.0f} ({rv}|{rl}) {to:4.2f}"
        full, tf = timed(optimise_strokes, strokes, HOME, OptimiseOptions())
        df = pen_up_length(full, HOME)
        row += f"{df:7.0f} n={len(full):<5d} {tf:4.2f}"
        print(row)
        key = name.split(" #")[0]
        if vg:
            agg.setdefault(f"{key}: DHI/vpype greedy", []).append(d / vg)
            agg.setdefault(f"{key}: DHI/vpype 2opt", []).append(d / v2)
        if lk:
            agg.setdefault(f"{key}: DHI/LKH", []).append(d / lk)
        agg.setdefault(f"{key}: DHI order seconds", []).append(to)
        agg.setdefault(f"{key}: DHI full pipeline seconds", []).append(tf)
    print("\nsummary (mean over seeds):")
    for k, v in agg.items():
        print(f"  {k:<44} {np.mean(v):6.3f}")
    if not have_vpype:
        print("  vpype is not installed: no vpype baseline in this run")
    if not have_lkh:
        print("  elkai is not installed: no LKH baseline in this run")


def bench_stream(lines_n: int) -> None:
    """The emulator runs in its own process (as the controller would), so the sender and the
    emulator do not share one interpreter lock."""
    import signal
    import subprocess

    from daemon.plot.grbl import GrblStreamer, Job, open_port

    rng = np.random.default_rng(0)
    pts = np.cumsum(rng.normal(0, 0.3, (lines_n, 2)), axis=0) + 50
    lines = ["G21 G90 F3000"] + [f"G1 X{x:.3f} Y{y:.3f}" for x, y in pts]
    nbytes = sum(len(ln) + 1 for ln in lines)
    line_rate = 115200 / 10
    print(
        f"\n== streaming {len(lines)} short G1 lines ({nbytes} bytes) to the emulator at 115200 baud"
    )
    print(f"{'mode':<12}{'seconds':>9}{'bytes/s':>10}{'of line rate':>14}  emulator")
    results = {}
    for mode in ("count", "response"):
        emu = subprocess.Popen(
            [sys.executable, "-m", "daemon.plot.fakegrbl", "--speed", "0", "--baud", "115200"],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert emu.stdout is not None
            path = emu.stdout.readline().strip()
            port = open_port(path)
            try:
                s = GrblStreamer(port, mode=mode)
                s.connect()
                t0 = time.perf_counter()
                res = s.stream(Job(lines=lines))
                dt = time.perf_counter() - t0
            finally:
                port.close()
        finally:
            emu.send_signal(signal.SIGINT)
            tail = emu.communicate(timeout=10)[0].strip()
        rate = nbytes / dt
        results[mode] = dt
        print(f"{mode:<12}{dt:9.2f}{rate:10.0f}{rate / line_rate:13.1%}  {tail}")
        assert res.acked == len(lines)
    print(
        f"character counting is {results['response'] / results['count']:.2f}x faster than send-response"
    )
    print(f"(the wire time alone is {nbytes / line_rate:.2f} s; status polls add '?' bytes)")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="smaller sets, one seed")
    p.add_argument("--lkh-max", type=int, default=200, help="largest set given to LKH (slow)")
    args = p.parse_args()
    os.environ.setdefault("DHI_STATE_DIR", tempfile.mkdtemp())
    sizes = [50, 200] if args.quick else [50, 200, 1000]
    bench_order(sizes, args.lkh_max, 1 if args.quick else 2)
    bench_stream(500 if args.quick else 2000)
    return 0


if __name__ == "__main__":
    sys.exit(main())
