"""Applet preview frames per second: gnomon render + Tk photo update, against a plain blit.

    python benchmarks/bench_applet.py [--frames 300] [--size 256] [--repeat 3]

Rows:
  blit           a precomputed 256² frame into the Tk photo (the floor: Tk's cost alone)
  render         daemon.hatch.gnomon.render_gnomon alone (no Tk)
  render+blit    a new gnomon for a new light every frame, shown in the photo
  applet drag    the real applet window, dragged with generated mouse events: what the
                 user sees while dragging (each frame = one preview rendered and shown)

Needs an X display: uses $DISPLAY, else starts a private Xvfb. The target is >= 20 fps
(judged on the median round; the best round is the least disturbed by other load).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import select
import shutil
import subprocess
import sys
import time
import tkinter as tk
from collections.abc import Iterator
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from daemon.hatch.gnomon import render_gnomon  # noqa: E402
from tk_applet import photo  # noqa: E402

TARGET_FPS = 20.0


@contextlib.contextmanager
def display() -> Iterator[str]:
    if os.environ.get("DISPLAY"):
        yield os.environ["DISPLAY"]
        return
    if shutil.which("Xvfb") is None:
        sys.exit("bench_applet: no DISPLAY and no Xvfb (apt-get install xvfb)")
    number = next(n for n in range(181, 999, 7) if not Path(f"/tmp/.X{n}-lock").exists())
    r, w = os.pipe()
    proc = subprocess.Popen(
        ["Xvfb", f":{number}", "-displayfd", str(w), "-screen", "0", "1280x800x24", "-noreset"]
        + ["-nolisten", "tcp"],
        pass_fds=(w,),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    os.close(w)
    if not select.select([r], [], [], 20)[0]:
        proc.kill()
        sys.exit("bench_applet: Xvfb did not start")
    os.read(r, 64)
    os.environ["DISPLAY"] = f":{number}"
    try:
        yield f":{number}"
    finally:
        proc.terminate()
        proc.wait(10)
        os.close(r)


def lights(n: int) -> list[tuple[float, float]]:
    return [((7.3 * i) % 360.0, 5.0 + (i * 1.7) % 80.0) for i in range(n)]


def bench_blit(root: tk.Tk, img: tk.PhotoImage, frames: int, size: int) -> float:
    frame = render_gnomon(135.0, 40.0, size=size)
    alt = 255 - frame  # alternate, so Tk cannot skip an unchanged frame
    t0 = time.perf_counter()
    for i in range(frames):
        photo.show(img, frame if i % 2 else alt)
        root.update_idletasks()
    return frames / (time.perf_counter() - t0)


def bench_render(frames: int, size: int) -> float:
    ls = lights(frames)
    t0 = time.perf_counter()
    for az, el in ls:
        render_gnomon(az, el, size=size)
    return frames / (time.perf_counter() - t0)


def bench_render_blit(root: tk.Tk, img: tk.PhotoImage, frames: int, size: int) -> float:
    ls = lights(frames)
    t0 = time.perf_counter()
    for az, el in ls:
        photo.show(img, render_gnomon(az, el, size=size))
        root.update_idletasks()
    return frames / (time.perf_counter() - t0)


def bench_applet_drag(frames: int) -> tuple[float, int, int]:
    """Drag the real applet's dial in a circle; count the previews it actually showed."""
    from tk_applet.app import AppletApp

    root = tk.Tk(className="DHI")
    # No daemon is needed for the preview; an endpoint nobody listens on keeps it local.
    app = AppletApp(root, "tcp://127.0.0.1:9", beat=5.0)
    try:
        for _ in range(20):
            root.update()
        dial = app.dial
        x0, y0 = dial.to_xy(0, 30)
        dial.event_generate("<ButtonPress-1>", x=int(x0), y=int(y0))
        root.update()
        start_frames, moves = app.preview_frames, 0
        t0 = time.perf_counter()
        for az, el in lights(frames):
            x, y = dial.to_xy(az, el)
            dial.event_generate("<B1-Motion>", x=int(x), y=int(y), state=0x100)
            moves += 1
            root.update()  # one turn of the event loop per mouse event, as under a real drag
        elapsed = time.perf_counter() - t0
        dial.event_generate("<ButtonRelease-1>", x=int(x), y=int(y))
        shown = app.preview_frames - start_frames
        return shown / elapsed, shown, moves
    finally:
        app.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--repeat", type=int, default=3, help="rounds; best and median shown")
    args = parser.parse_args()
    with display() as disp:
        root = tk.Tk()
        img = tk.PhotoImage(master=root, width=args.size, height=args.size)
        tk.Label(root, image=img).pack()
        root.update()
        render_gnomon(0.0, 45.0, size=args.size)  # warm the renderer's per-size cache
        n = args.frames
        runs: dict[str, list[float]] = {"blit": [], "render": [], "both": [], "drag": []}
        # Rounds interleave the paths, so a busy machine slows them all alike.
        for _ in range(args.repeat):
            runs["blit"].append(bench_blit(root, img, n, args.size))
            runs["render"].append(bench_render(n, args.size))
            runs["both"].append(bench_render_blit(root, img, n, args.size))
        root.destroy()
        for _ in range(args.repeat):
            drag_fps, shown, moves = bench_applet_drag(n)
            runs["drag"].append(drag_fps)

    best = {k: max(v) for k, v in runs.items()}
    median = {k: float(np.median(v)) for k, v in runs.items()}
    names = {
        "blit": "blit (baseline)",
        "render": "render",
        "both": "render+blit",
        "drag": f"applet drag ({shown}/{moves} moves shown)",
    }
    print(
        f"applet preview, {args.size}² gnomon, {n} frames x {args.repeat} rounds, "
        f"display {disp}, {os.cpu_count()} CPUs"
    )
    print(
        f"{'path':<38} {'best fps':>9} {'median':>9} {'ms/frame':>9} {'vs blit':>8} {'>=20 fps':>9}"
    )
    for key, name in names.items():
        fps = best[key]
        ok = "yes" if median[key] >= TARGET_FPS else "NO"
        print(
            f"{name:<38} {fps:9.1f} {median[key]:9.1f} {1000 / fps:9.2f} "
            f"{fps / best['blit']:8.3f} {ok:>9}"
        )
    return 0 if min(median["both"], median["drag"]) >= TARGET_FPS else 1


if __name__ == "__main__":
    sys.exit(main())
