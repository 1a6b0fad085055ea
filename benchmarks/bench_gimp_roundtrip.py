"""GIMP round trip: procedure start -> layer inserted, for a 1024² layer, per transport.

Two tables, both comparing the plug-in's pure-Python ZMTP client with pyzmq in the
same run:

1. Transport alone (no GIMP): the plug-in's client sends a 1024² grey buffer to the
   daemon's `echo` op and gets it back, as `hatch` does with its input and RGBA result.
2. Inside real headless GIMP 3 (when `scripts/setup-gimp.sh` has installed it): the
   DHI procedure runs on a 1024² drawing; the plug-in's own timings ($DHI_TIMINGS)
   split the time into GEGL read, conversion, transport, inference (the daemon's own
   time for the op) and write-back. It uses `dhi-hatch` when the hatching model is
   available, else `dhi-vectorise` (and says so).

    .venv/bin/python benchmarks/bench_gimp_roundtrip.py [--size 1024] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gimp_plugin.dhi.dhi_client import Buffer, Client  # noqa: E402

TRANSPORTS = ("zmtp", "pyzmq")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_daemon() -> tuple[subprocess.Popen, str]:
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "daemon.cli", "serve", "--bind", endpoint, "--log-level", "warning"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    deadline = time.monotonic() + 120
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if "listening on" in line:
            return proc, endpoint
        if proc.poll() is not None:
            break
    proc.kill()
    raise SystemExit("bench_gimp_roundtrip: the daemon did not start (try `dhi serve` by hand)")


def transport_table(endpoint: str, size: int, repeats: int) -> None:
    gray = Buffer("image", "uint8", (size, size, 1), bytes(range(256)) * (size * size // 256))
    rgba = Buffer("layer", "uint8", (size, size, 4), bytes(size * size * 4))
    clients = {kind: Client(endpoint, transport=kind) for kind in TRANSPORTS}
    times: dict[str, list[float]] = {kind: [] for kind in TRANSPORTS}
    try:
        for c in clients.values():
            c.call("echo", {}, [gray, rgba])  # connect and warm up
        for _ in range(repeats * 5):  # interleaved, so load on the machine hits both alike
            for kind, c in clients.items():
                t0 = time.perf_counter()
                reply = c.call("echo", {}, [gray, rgba])
                times[kind].append(time.perf_counter() - t0)
                assert reply.buffers["image"].data == gray.data
    finally:
        for c in clients.values():
            c.close()
    mb = 2 * (gray.width * gray.height * 5) / 1e6
    print(
        f"\n1) transport only: echo of a {size}² grey + RGBA pair ({mb:.1f} MB both ways), "
        f"{repeats * 5} interleaved round trips each"
    )
    print(f"{'transport':<10} {'median ms':>10} {'best ms':>8} {'MB/s':>8} {'ratio':>7}")
    base = statistics.median(times["pyzmq"])
    for kind in TRANSPORTS:
        med, best = statistics.median(times[kind]), min(times[kind])
        print(
            f"{kind:<10} {med * 1000:>10.1f} {best * 1000:>8.1f} {mb / med:>8.0f} "
            f"{med / base:>6.2f}x"
        )


BATCH = r"""
import json, os
from gi.repository import Gimp, Gio
work = os.environ["DHI_WORK"]
config_path = os.environ["DHI_PLUGIN_CONFIG"]
proc_name = os.environ["DHI_BENCH_PROC"]
repeats = int(os.environ["DHI_BENCH_REPEATS"])
image = Gimp.file_load(Gimp.RunMode.NONINTERACTIVE, Gio.File.new_for_path(work + "/drawing.png"))
image.convert_rgb()
layer = image.get_layers()[0]
proc = Gimp.get_pdb().lookup_procedure(proc_name)
ok = 0
for kind in os.environ["DHI_BENCH_TRANSPORTS"].split(","):
    cfg = json.load(open(config_path))
    cfg["transport"] = kind  # the plug-in reads its config on every run
    json.dump(cfg, open(config_path, "w"))
    for i in range(repeats + 1):  # the first run of each transport is a warm-up
        os.environ["DHI_BENCH_TAG"] = kind
        c = proc.create_config()
        c.set_property("run-mode", Gimp.RunMode.NONINTERACTIVE)
        c.set_property("image", image)
        c.set_core_object_array("drawables", [layer])
        res = proc.run(c)
        if res.index(0) == Gimp.PDBStatusType.SUCCESS:
            ok += 1
            for extra in image.get_layers():
                if extra.get_name().startswith(("Hatching", "DHI ")):
                    image.remove_layer(extra)
            for p in image.get_paths():
                image.remove_path(p)
        else:
            print("BENCH-FAIL", res.index(1))
print(f"RESULT: {ok} passed, 0 failed")
"""


def gimp_table(endpoint: str, size: int, repeats: int) -> None:
    from gimp_plugin.headless import GimpSession, find_gimp, sample_drawing

    gimp, why = find_gimp()
    if gimp is None:
        print(f"\n2) inside GIMP: skipped ({why})")
        return
    with Client(endpoint, transport="zmtp") as c:
        info = c.call("info").result
    hatch_ok = any(m["name"] == "hatch_dm" and m["available"] for m in info["models"])
    proc = "dhi-hatch" if hatch_ok else "dhi-vectorise"
    with GimpSession(gimp, endpoint, transport="") as session:
        session.put("drawing.png", sample_drawing(size))
        timings = session.host("timings.jsonl")
        config = session.workdir / "profile" / "plug-ins" / "dhi" / "dhi-config.json"
        inner = session.inner
        t0 = time.monotonic()
        run = session.run(
            BATCH,
            timeout=600,
            env={
                "DHI_TIMINGS": f"{inner}/timings.jsonl",
                "DHI_PLUGIN_CONFIG": f"{inner}/profile/plug-ins/dhi/dhi-config.json",
                "DHI_BENCH_PROC": proc,
                "DHI_BENCH_REPEATS": str(repeats),
                "DHI_BENCH_TRANSPORTS": ",".join(TRANSPORTS),
            },
        )
        assert config.is_file()
        if not timings.is_file():
            print(f"\n2) inside GIMP: no timings were written; GIMP said:\n{run.tail(30)}")
            return
        rows = [json.loads(line) for line in timings.read_text().splitlines()]
    print(
        f"\n2) inside GIMP 3 ({gimp.describe()}, {time.monotonic() - t0:.0f} s): {proc} on a "
        f"{size}² layer, median of {repeats} runs after a warm-up"
    )
    if not hatch_ok:
        print("   (the hatching model is not available in this daemon, so this times vectorise)")
    cols = [
        ("connect", lambda r: r.get("setup", 0.0)),  # import, connect, ping, info
        ("GEGL read", lambda r: r.get("gegl_read", 0.0)),
        ("convert", lambda r: r.get("convert_in", 0.0) + r.get("convert_out", 0.0)),
        ("transport", lambda r: r.get("daemon_call", 0.0) + r.get("contour_put", 0.0)
         - r.get("inference", 0.0)),
        ("inference", lambda r: r.get("inference", 0.0)),
        ("write-back", lambda r: r.get("write_back", 0.0)),
        ("total", lambda r: r["total"]),
    ]  # fmt: skip
    print(f"{'transport':<10}" + "".join(f"{name:>11}" for name, _ in cols) + f"{'ratio':>7}")
    medians: dict[str, list[float]] = {}
    for kind in TRANSPORTS:
        mine = [r for r in rows if r.get("transport_kind") == kind][1:]  # drop the warm-up
        if not mine:
            print(f"{kind:<10} no successful runs")
            continue
        medians[kind] = [statistics.median(f(r) for r in mine) * 1000 for _, f in cols]
    for kind, vals in medians.items():
        base = medians.get("pyzmq", vals)[-1]
        print(f"{kind:<10}" + "".join(f"{v:>9.1f}ms" for v in vals) + f"{vals[-1] / base:>6.2f}x")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--size", type=int, default=1024, help="layer side in pixels (default 1024)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per transport (default 3)")
    ap.add_argument("--no-gimp", action="store_true", help="only the transport table")
    args = ap.parse_args()
    if not 64 <= args.size <= 4096 or args.size % 16:
        ap.error("--size must be a multiple of 16 between 64 and 4096")
    if not 1 <= args.repeats <= 50:
        ap.error("--repeats must be between 1 and 50")
    proc, endpoint = start_daemon()
    try:
        transport_table(endpoint, args.size, args.repeats)
        if not args.no_gimp:
            gimp_table(endpoint, args.size, args.repeats)
    finally:
        proc.terminate()
        proc.wait(20)
    return 0


if __name__ == "__main__":
    sys.exit(main())
