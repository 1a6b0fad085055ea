"""Studio mode under load: throughput and latency with batching off vs on, and CURVE cost.

1. **Batching**, two daemons in the same run, one after the other, each with one worker
   process on the CPU (`--device cpu`): `--max-batch 1` (off, the baseline) and
   `--max-batch 8 --max-wait-ms 5` (on). Closed-loop clients (each sends its next request
   when the last one is answered); requests/s, p50 and p99 latency, the mean batch size:
   - `hatch`, the real op with the shipped model, on 256x256 contour drawings from 1, 4 and
     16 clients (each request its own seed);
   - `vectorise`, the real op with the shipped segmentation net, on 128x128 crops of the
     bundled line drawings from 1, 4 and 16 clients (the net is batched, the graph stage
     runs per request);
   - `bench_net` (a fixed 4-layer CNN) on 128x128 images from 1, 4, 16 and 32 clients.
2. **CURVE**, a plain-TCP daemon and a CURVE daemon on loopback, measured interleaved:
   - transport only: a 1024x1024 RGBA image round trip through `echo` (4 MiB each way);
   - end to end: a real `hatch` request on a 1024x1024 RGBA canvas (4 MiB in, a 4 MiB
     RGBA layer out), which is what an artist's GIMP sends;
   and, for scale, the raw XSalsa20-Poly1305 throughput of the libsodium that pyzmq's
   libzmq uses, which bounds what CurveZMQ can cost (docs/studio.md, "CURVE overhead");
   - with per-buffer compression (protocol `codec`, zstd level 1 both ways): a real line
     drawing (samples/lines/doodle_4_pen4.png scaled to 1024x1024 RGBA, alpha 255) and the
     incompressible noise image, plain+zstd vs CURVE+zstd and plain-raw vs CURVE+zstd; plain
     zstd/zlib vs plain raw on loopback (what `compress="auto"` avoids there), and the link
     speed below which compressing pays (what "auto" does for remote endpoints);
   - where `ip netns` is permitted (root): a client in a network namespace that this
     benchmark makes, over a veth pair shaped with `tc ... tbf` to 100 Mbit/s and 1 Gbit/s
     (and unshaped), CURVE raw vs CURVE+zstd: the measured version of that estimate. Traffic
     goes only to that test-made namespace.

    python benchmarks/bench_studio.py [--full] [--only batching|curve]

The target for CURVE is <= 1.3x plain; both ratios are printed as measured.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import glob
import ipaddress
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from daemon_harness import start_daemon, stop_daemon  # noqa: E402

from daemon import protocol, security  # noqa: E402
from daemon.client import Client  # noqa: E402
from daemon.weights import WEIGHTS_DIR  # noqa: E402

NET_LEVELS = (1, 4, 16, 32)
HATCH_LEVELS = (1, 4, 16)
SEG_LEVELS = (1, 4, 16)
LIGHT = {"azimuth": 135.0, "elevation": 40.0}

# (seed) -> (op, args, buffers)
Request = Callable[[int], tuple[str, dict[str, Any], list[tuple[str, np.ndarray]]]]


def wait_worker(endpoint: str, timeout: float = 300, client: Client | None = None) -> None:
    deadline = time.monotonic() + timeout
    c = client or Client(endpoint)
    try:
        while time.monotonic() < deadline:
            workers = c.stats()["workers"]
            if workers and workers[0]["ready"]:
                return
            time.sleep(0.2)
    finally:
        if client is None:
            c.close()
    raise RuntimeError("the worker process did not come up")


def drawing(h: int, w: int, rgba: bool = False) -> np.ndarray:
    """A contour drawing: a box on a ground line with a circle; grey, or black lines on a
    transparent RGBA layer (as the GIMP plug-in sends a line layer)."""
    grey = np.full((h, w), 255, np.uint8)
    t = max(2, h // 128)
    cv2.rectangle(grey, (w // 3, h // 3), (2 * w // 3, 2 * h // 3), 0, t)
    cv2.circle(grey, (w // 2, h // 4), h // 10, 0, t)
    cv2.line(grey, (w // 8, 2 * h // 3), (7 * w // 8, 2 * h // 3), 0, t)
    if not rgba:
        return grey[:, :, None]
    out = np.zeros((h, w, 4), np.uint8)
    out[:, :, 3] = 255 - grey
    return out


def load(endpoint: str, clients: int, per_client: int, request: Request) -> dict[str, Any]:
    latencies: list[float] = []
    batches: list[int] = []
    lock = threading.Lock()
    go = threading.Barrier(clients)

    def artist(k: int) -> None:
        with Client(endpoint, timeout=300) as c:
            c.ensure_connected()
            go.wait()
            for i in range(per_client):
                op, args, buffers = request(k * 1000 + i)
                t0 = time.perf_counter()
                r = c.call(op, args, buffers, busy_retries=1000)
                with lock:
                    latencies.append(time.perf_counter() - t0)
                    info = r.result.get("info", {})  # vectorise reports it there
                    batches.append(int(r.result.get("batch", info.get("batch", 1))))

    threads = [threading.Thread(target=artist, args=(k,)) for k in range(clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return {
        "wall": time.perf_counter() - t0,
        "n": len(latencies),
        "latencies": np.asarray(latencies),
        "batches": np.asarray(batches),
    }


def table(title: str, levels: tuple[int, ...], off: dict, on: dict) -> None:
    print(f"\n{title}")
    print(
        f"{'clients':<9}{'off req/s':>10}{'p50 ms':>9}{'p99 ms':>9}"
        f"{'on req/s':>10}{'p50 ms':>9}{'p99 ms':>9}{'batch':>7}{'on/off':>8}"
    )
    for k in levels:
        a, b = off[k], on[k]
        print(
            f"{k:<9}{a['rps']:>10.1f}{a['p50']:>9.1f}{a['p99']:>9.1f}"
            f"{b['rps']:>10.1f}{b['p50']:>9.1f}{b['p99']:>9.1f}{b['batch']:>7.2f}"
            f"{b['rps'] / a['rps']:>7.2f}x"
        )


def pooled(runs: list[dict[str, Any]]) -> dict[str, float]:
    """Several load runs of one setting as one: total requests over total time."""
    lat = np.concatenate([r["latencies"] for r in runs]) * 1000
    p50, p99 = np.percentile(lat, [50, 99])
    return {
        "rps": sum(r["n"] for r in runs) / sum(r["wall"] for r in runs),
        "p50": p50,
        "p99": p99,
        "batch": float(np.mean(np.concatenate([r["batches"] for r in runs]))),
    }


def line_crops(side: int = 128) -> list[np.ndarray]:
    """Crops of the bundled line drawings (samples/lines) with some ink in them."""
    from daemon.imageio import load_image

    out = []
    for path in sorted((ROOT / "samples" / "lines").glob("*.png")):
        img = load_image(path)
        for y in range(0, img.shape[0] - side + 1, side):
            for x in range(0, img.shape[1] - side + 1, side):
                c = np.ascontiguousarray(img[y : y + side, x : x + side])
                if 0.02 < float((c < 128).mean()) < 0.2:
                    out.append(c)
    return out


def batching(tmp: Path, quick: bool) -> None:
    net_img = np.random.default_rng(0).integers(0, 255, (128, 128, 3), dtype=np.uint8)
    canvas = drawing(256, 256)
    have_hatch = (WEIGHTS_DIR / "hatch_dm.pt").exists()
    have_seg = (WEIGHTS_DIR / "seg.pt").exists()
    crops = line_crops()

    def net(seed: int):
        return "bench_net", {"seed": seed}, [("image", net_img)]

    def hatch(seed: int):
        return "hatch", {**LIGHT, "seed": seed % 100_000}, [("image", canvas)]

    def seg(seed: int):
        return "vectorise", {"i_max": 4}, [("image", crops[seed % len(crops)])]

    net_total = 16 if quick else 64  # requests per level and setting, in two halves
    hatch_total = 16 if quick else 64
    seg_total = 16 if quick else 64
    common = ("--procs", "1", "--device", "cpu", "--max-jobs-per-client", "8")
    daemons = {
        "off": start_daemon(tmp, *common, "--max-batch", "1", "--max-jobs-total", "64"),
        "on": start_daemon(
            tmp, *common, "--max-batch", "8", "--max-wait-ms", "5", "--max-jobs-total", "64"
        ),
    }
    cases: list[tuple[str, Request, tuple[int, ...], int]] = []
    if have_hatch:
        cases.append(("hatch", hatch, HATCH_LEVELS, hatch_total))
    if have_seg and crops:
        cases.append(("seg", seg, SEG_LEVELS, seg_total))
    cases.append(("net", net, NET_LEVELS, net_total))
    results: dict[str, dict[str, dict[int, dict[str, float]]]] = {"off": {}, "on": {}}
    try:
        for d in daemons.values():
            wait_worker(d.endpoint)
        for name, request, levels, total in cases:
            for d in daemons.values():
                load(d.endpoint, 2, 2, request)  # warm-up (ONNX session, allocations)
            for k in levels:
                per = max(1, total // k // 2)
                runs: dict[str, list[dict[str, Any]]] = {"off": [], "on": []}
                # ABBA: the machine's other load drifts; both settings see it alike.
                for label in ("off", "on", "on", "off"):
                    runs[label].append(load(daemons[label].endpoint, k, per, request))
                for label in runs:
                    results[label].setdefault(name, {})[k] = pooled(runs[label])
    finally:
        for d in daemons.values():
            stop_daemon(d)
    if have_hatch:
        table(
            "hatch, 256x256 contour -> 128 px working frame (shipped hatch_dm), "
            "1 worker process, CPU",
            HATCH_LEVELS,
            results["off"]["hatch"],
            results["on"]["hatch"],
        )
    else:
        print("\nhatch: skipped, daemon/weights/hatch_dm.pt is not built")
    if "seg" in results["on"]:
        table(
            f"vectorise, 128x128 line-drawing crops ({len(crops)} of samples/lines, shipped seg "
            "net on ONNX Runtime, i_max 4), 1 worker process, CPU",
            SEG_LEVELS,
            results["off"]["seg"],
            results["on"]["seg"],
        )
    else:
        print("\nvectorise: skipped, daemon/weights/seg.pt is not built")
    table(
        "bench_net 128x128 (4-layer CNN), 1 worker process, CPU",
        NET_LEVELS,
        results["off"]["net"],
        results["on"]["net"],
    )
    print(
        "(off: --max-batch 1; on: --max-batch 8 --max-wait-ms 5; batch: mean requests per "
        "forward pass with batching on; closed-loop clients, runs interleaved off/on/on/off)"
    )


def sodium_mb_s(size: int = 4 << 20) -> tuple[str, float] | None:
    """Raw crypto_box (XSalsa20-Poly1305) throughput of the libsodium bundled with pyzmq's
    libzmq, which does CurveZMQ's per-message encryption; None where it cannot be found."""
    import zmq

    libs = glob.glob(os.path.join(os.path.dirname(zmq.__file__), "..", "pyzmq.libs", "libsod*"))
    if not libs:
        return None
    try:
        lib = ctypes.CDLL(libs[0])
        lib.sodium_init()
        lib.sodium_version_string.restype = ctypes.c_char_p
        fn = lib.crypto_box_easy_afternm
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_void_p] * 2 + [ctypes.c_ulonglong] + [ctypes.c_void_p] * 2
    key, nonce = ctypes.create_string_buffer(32), ctypes.create_string_buffer(24)
    msg, box = ctypes.create_string_buffer(size), ctypes.create_string_buffer(size + 16)
    times = []
    for _ in range(8):
        t0 = time.perf_counter()
        fn(box, msg, size, nonce, key)
        times.append(time.perf_counter() - t0)
    return lib.sodium_version_string().decode(), size / min(times) / 1e6


def line_canvas(size: int = 1024) -> np.ndarray:
    """A bundled line drawing (anti-aliased ink on white) scaled to size x size RGBA."""
    grey = cv2.imread(str(ROOT / "samples" / "lines" / "doodle_4_pen4.png"), cv2.IMREAD_GRAYSCALE)
    grey = cv2.resize(grey, (size, size), interpolation=cv2.INTER_LINEAR)
    return np.dstack([grey, grey, grey, np.full_like(grey, 255)])


def interleaved(fns: dict[str, Callable[[], None]], rounds: int) -> dict[str, float]:
    """Median ms of each call, the calls alternating so outside load hits them alike."""
    for go in fns.values():
        go()  # warm-up
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for label, go in fns.items():
            t0 = time.perf_counter()
            go()
            times[label].append(1000 * (time.perf_counter() - t0))
    return {k: statistics.median(v) for k, v in times.items()}


def codec_ms(img: np.ndarray, codec: str, rounds: int = 5) -> tuple[float, float, int]:
    """Best-of encode and decode ms for one buffer, and its compressed size."""
    raw = memoryview(img).cast("B")
    enc, dec = [], []
    packed = b""
    for _ in range(rounds):
        t0 = time.perf_counter()
        packed = protocol.compress_frame(codec, raw) or b""
        enc.append(time.perf_counter() - t0)
        if packed:
            t0 = time.perf_counter()
            protocol.decompress_frame(codec, packed, img.nbytes, "bench")
            dec.append(time.perf_counter() - t0)
    return 1000 * min(enc), 1000 * min(dec or [0.0]), len(packed) or img.nbytes


def compression(
    plain: Any, secure: Any, keys: dict[str, str], img: np.ndarray, quick: bool
) -> None:
    """Echo round trips with per-buffer compression, and what it buys on a real link."""
    line = line_canvas()
    rounds = 16 if quick else 40
    clients = {
        "plain raw": Client(plain.endpoint, timeout=300, compress="off"),
        "plain zstd": Client(plain.endpoint, timeout=300, compress="zstd"),
        "plain zlib": Client(plain.endpoint, timeout=300, compress="zlib"),
        "CURVE raw": Client(secure.endpoint, timeout=300, compress="off", **keys),
        "CURVE zstd": Client(secure.endpoint, timeout=300, compress="zstd", **keys),
    }

    def echo(c: Client, payload: np.ndarray) -> Callable[[], None]:
        def go() -> None:
            assert np.array_equal(
                c.call("echo", {}, [("image", payload)]).buffers["image"], payload
            )

        return go

    ms: dict[tuple[str, str], float] = {}
    for name, payload in (("line", line), ("noise", img)):
        labels = list(clients) if name == "line" else ["plain zstd", "CURVE zstd"]
        got = interleaved({k: echo(clients[k], payload) for k in labels}, rounds)
        ms.update({(name, k): v for k, v in got.items()})
    for c in clients.values():
        c.close()
    sizes = {name: codec_ms(p, "zstd") for name, p in (("line", line), ("noise", img))}
    zlib_line = codec_ms(line, "zlib")
    print(
        f"\nwith compression (protocol codec, zstd level {protocol.ZSTD_LEVEL}, both ways), "
        "1024x1024 RGBA echo on loopback, medians"
    )
    print(
        f"  line drawing: 4 MiB -> {sizes['line'][2] / 1e6:.2f} MB zstd "
        f"({line.nbytes / sizes['line'][2]:.1f}x; encode {sizes['line'][0]:.1f} ms, decode "
        f"{sizes['line'][1]:.1f} ms), {zlib_line[2] / 1e6:.2f} MB zlib (encode "
        f"{zlib_line[0]:.1f} ms, decode {zlib_line[1]:.1f} ms); noise: incompressible, sent raw"
    )
    print(f"{'comparison':<44}{'base ms':>9}{'ms':>9}{'ratio':>8}  why")
    rows = [
        (
            "line: CURVE+zstd vs plain+zstd",
            ("line", "plain zstd"),
            ("line", "CURVE zstd"),
            "CURVE now encrypts ~1 MB, not 4 MiB, each way",
        ),
        (
            "line: CURVE+zstd vs plain raw",
            ("line", "plain raw"),
            ("line", "CURVE zstd"),
            "on loopback the codec costs more than the copy it saves",
        ),
        (
            "line: CURVE+zstd vs CURVE raw",
            ("line", "CURVE raw"),
            ("line", "CURVE zstd"),
            "the codec against the crypto it saves",
        ),
        (
            "noise: CURVE+zstd vs plain+zstd",
            ("noise", "plain zstd"),
            ("noise", "CURVE zstd"),
            "zstd gives up fast; 4 MiB crypto as raw",
        ),
        (
            "line: plain+zstd vs plain raw (auto: off)",
            ("line", "plain raw"),
            ("line", "plain zstd"),
            "why auto never compresses on loopback",
        ),
        (
            "line: plain+zlib vs plain raw",
            ("line", "plain raw"),
            ("line", "plain zlib"),
            "GIMP's fallback codec, slower still",
        ),
    ]
    for label, base, new, why in rows:
        b, n = ms[base], ms[new]
        print(f"{label:<44}{b:>9.2f}{n:>9.2f}{n / b:>7.2f}x  {why}")
    # What "auto" decides for remote endpoints (always CURVE): the loopback cost of the codec
    # against the wire time it saves (two transfers per round trip). An estimate, labelled so.
    saved = 2 * (line.nbytes - sizes["line"][2])
    for label, raw_k, z_k in (
        ("CURVE", "CURVE raw", "CURVE zstd"),
        ("plain", "plain raw", "plain zstd"),
    ):
        extra = ms[("line", z_k)] - ms[("line", raw_k)]
        if extra > 0:
            print(
                f"{label}: compression pays on links below {saved * 8 / extra / 1e3:.0f} Mbit/s "
                f"on this CPU (+{extra:.1f} ms per round trip saves {saved / 1e6:.1f} MB of wire)"
            )
    for mbit in (100, 1000):
        wire = {
            k: 2 * n * 8 / (mbit * 1e3) for k, n in (("raw", line.nbytes), ("z", sizes["line"][2]))
        }
        p_raw = ms[("line", "plain raw")] + wire["raw"]
        c_z = ms[("line", "CURVE zstd")] + wire["z"]
        p_z = ms[("line", "plain zstd")] + wire["z"]
        c_raw = ms[("line", "CURVE raw")] + wire["raw"]
        print(
            f"estimate at {mbit} Mbit/s (loopback median + wire time), line: plain raw "
            f"{p_raw:.0f} ms, plain+zstd {p_z:.0f}, CURVE raw {c_raw:.0f}, CURVE+zstd {c_z:.0f} "
            f"-> CURVE+zstd vs plain raw {c_z / p_raw:.2f}x, vs plain+zstd {c_z / p_z:.2f}x"
        )
    r1 = ms[("line", "CURVE zstd")] / ms[("line", "plain zstd")]
    r2 = ms[("line", "CURVE zstd")] / ms[("line", "plain raw")]
    print(
        f"target <= 1.30x: line drawing CURVE+zstd vs plain+zstd {r1:.2f}x "
        f"({'met' if r1 <= 1.3 else 'missed'}); CURVE+zstd vs plain raw on loopback {r2:.2f}x "
        f"({'met' if r2 <= 1.3 else 'missed'}); raw noise CURVE vs plain: see the echo row above"
    )


NS_CLIENT = """
import json, statistics, sys, time
import numpy as np
from daemon.client import Client
endpoint, server_key, client_key, rounds = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
img = np.load(sys.argv[5])
clients = {m: Client(endpoint, timeout=300, server_key=server_key, client_key=client_key,
                     compress=m) for m in ("off", "zstd")}
times = {m: [] for m in clients}
for i in range(rounds + 1):
    for m, c in clients.items():
        t0 = time.perf_counter()
        r = c.call("echo", {}, [("image", img)])
        assert np.array_equal(r.buffers["image"], img)
        if i:  # the first round connects and warms up
            times[m].append(1000 * (time.perf_counter() - t0))
print(json.dumps({m: statistics.median(v) for m, v in times.items()}))
"""


def _sh(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)


@contextlib.contextmanager
def veth_link() -> Any:
    """A network namespace joined to this host by a veth pair on a free 10.253.x.y/30;
    yields (namespace, host address, set_rate(mbit or None)), or None where not permitted."""
    if shutil.which("ip") is None or shutil.which("tc") is None:
        yield None
        return
    tag = str(os.getpid() % 100000)
    ns, host_if, ns_if = f"dhi-bench-{tag}", f"dhib{tag}h", f"dhib{tag}n"
    if _sh("ip", "netns", "add", ns).returncode != 0:
        yield None
        return
    try:
        used = []
        for line in _sh("ip", "-4", "route", "show", "table", "all").stdout.splitlines():
            words = [w for w in line.split() if w not in ("local", "broadcast")]
            with contextlib.suppress(ValueError, IndexError):
                used.append(ipaddress.ip_network(words[0], strict=False))
        free = (
            n
            for n in ipaddress.ip_network("10.253.0.0/16").subnets(new_prefix=30)
            if not any(n.overlaps(u) for u in used if u.prefixlen > 0)
        )
        net = next(free, None)
        if net is None:
            yield None
            return
        host_ip = str(list(net.hosts())[0])
        ns_ip = str(list(net.hosts())[1])
        in_ns = ("ip", "netns", "exec", ns)
        for cmd in (
            ("ip", "link", "add", host_if, "type", "veth", "peer", "name", ns_if),
            ("ip", "link", "set", ns_if, "netns", ns),
            ("ip", "addr", "add", f"{host_ip}/30", "dev", host_if),
            ("ip", "link", "set", host_if, "up"),
            (*in_ns, "ip", "addr", "add", f"{ns_ip}/30", "dev", ns_if),
            (*in_ns, "ip", "link", "set", ns_if, "up"),
            (*in_ns, "ip", "link", "set", "lo", "up"),
        ):
            if _sh(*cmd).returncode != 0:
                yield None
                return

        def set_rate(mbit: int | None) -> None:
            for pre, dev in (((), host_if), (in_ns, ns_if)):
                _sh(*pre, "tc", "qdisc", "del", "dev", dev, "root")
                if mbit is not None:  # a token bucket: the link's bandwidth, both ways
                    burst = f"{max(64, mbit)}kb"
                    tbf = ("tbf", "rate", f"{mbit}mbit", "burst", burst, "latency", "200ms")
                    _sh(*pre, "tc", "qdisc", "add", "dev", dev, "root", *tbf)

        yield ns, host_ip, set_rate
    finally:
        _sh("ip", "link", "del", host_if)
        _sh("ip", "netns", "del", ns)


def shaped_link(tmp: Path, curve_dir: Path, sec: Path, line: np.ndarray, quick: bool) -> None:
    """CURVE raw vs CURVE+zstd from a client across a shaped veth link (measured)."""
    with veth_link() as link:
        if link is None:
            print("shaped link: skipped (needs root for `ip netns` and `tc`)")
            return
        ns, host_ip, set_rate = link
        from daemon_harness import free_port

        d = start_daemon(
            tmp,
            "--procs",
            "0",
            "--curve-dir",
            str(curve_dir),
            endpoint=f"tcp://{host_ip}:{free_port()}",
        )
        np.save(tmp / "line.npy", line)
        (tmp / "ns_client.py").write_text(NS_CLIENT)
        rows = []
        try:
            for mbit, rounds in (
                (100, 3 if quick else 8),
                (1000, 8 if quick else 20),
                (None, 8 if quick else 20),
            ):
                set_rate(mbit)
                proc = subprocess.run(
                    [
                        "ip",
                        "netns",
                        "exec",
                        ns,
                        sys.executable,
                        str(tmp / "ns_client.py"),
                        d.endpoint,
                        str(curve_dir / "server.key"),
                        str(sec),
                        str(rounds),
                        str(tmp / "line.npy"),
                    ],
                    capture_output=True,
                    text=True,
                    timeout=600,
                    cwd=ROOT,
                    env={
                        **os.environ,
                        "PYTHONPATH": str(ROOT),
                        "DHI_CLIENT_CONFIG": str(tmp / "none.toml"),
                        "OMP_NUM_THREADS": "1",
                    },
                )
                if proc.returncode != 0:
                    print(f"shaped link {mbit} Mbit/s: client failed: {proc.stderr.strip()[-400:]}")
                    continue
                got = json.loads(proc.stdout.strip().splitlines()[-1])
                rows.append((mbit, got["off"], got["zstd"]))
        finally:
            set_rate(None)
            stop_daemon(d)
        print(
            "\nmeasured across a veth link to a test-made network namespace (tc tbf), CURVE "
            "daemon, line-drawing echo, medians"
        )
        print(f"{'link':<22}{'CURVE raw ms':>14}{'CURVE+zstd ms':>15}{'zstd/raw':>10}")
        for mbit, raw, z in rows:
            name = f"{mbit} Mbit/s" if mbit else "unshaped veth"
            print(f"{name:<22}{raw:>14.1f}{z:>15.1f}{z / raw:>9.2f}x")
        print(
            '(a remote endpoint always speaks CURVE, so this is the choice `compress="auto"` '
            "makes for it; < 1x: compressing is faster)"
        )


def curve(tmp: Path, quick: bool) -> None:
    import zmq

    img = np.random.default_rng(0).integers(0, 255, (1024, 1024, 4), dtype=np.uint8)
    canvas = drawing(1024, 1024, rgba=True)
    have_hatch = (WEIGHTS_DIR / "hatch_dm.pt").exists()
    curve_dir = tmp / "curve"
    security.new_keypair(curve_dir, "server")
    pub, sec = security.new_keypair(tmp / "client", "bench")
    security.authorise(pub, curve_dir)
    plain = start_daemon(tmp, "--procs", "1")
    secure = start_daemon(tmp, "--procs", "1", "--curve-dir", str(curve_dir))
    try:
        a = Client(plain.endpoint, timeout=300)
        b = Client(
            secure.endpoint, timeout=300, server_key=str(curve_dir / "server.key"), client_key=sec
        )
        wait_worker(plain.endpoint, client=a)
        wait_worker(secure.endpoint, client=b)

        def echo(c: Client) -> Callable[[], None]:
            def go() -> None:
                assert c.call("echo", {}, [("image", img)]).buffers["image"].shape == img.shape

            return go

        def hatch(c: Client) -> Callable[[], None]:
            def go() -> None:
                r = c.call("hatch", {**LIGHT, "seed": 3}, [("image", canvas)])
                assert r.buffers["layer"].shape == (1024, 1024, 4)

            return go

        cases = [("echo", echo, 24 if quick else 60)]
        if have_hatch:
            cases.append(("hatch", hatch, 10 if quick else 30))
        rows: dict[str, tuple[float, float]] = {}
        for name, make, rounds in cases:
            go_plain, go_curve = make(a), make(b)
            go_plain()  # warm-up: connection, worker, ONNX session
            go_curve()
            times: dict[str, list[float]] = {"plain": [], "curve": []}
            for _ in range(rounds):  # alternating, so load from elsewhere hits both alike
                for label, go in (("plain", go_plain), ("curve", go_curve)):
                    t0 = time.perf_counter()
                    go()
                    times[label].append(1000 * (time.perf_counter() - t0))
            rows[name] = (statistics.median(times["plain"]), statistics.median(times["curve"]))
        print(
            "\nCURVE vs plain TCP on loopback, 1024x1024 RGBA (4 MiB each way), "
            f"libzmq {zmq.zmq_version()} (pyzmq {zmq.__version__}), medians"
        )
        print(f"{'request':<36}{'plain ms':>10}{'CURVE ms':>10}{'ratio':>8}{'+ms':>9}")
        labels = {
            "echo": "echo (transport only)",
            "hatch": "hatch 1024x1024 canvas (end to end)",
        }
        for name, (p, s) in rows.items():
            print(f"{labels[name]:<36}{p:>10.2f}{s:>10.2f}{s / p:>7.2f}x{s - p:>9.2f}")
        if "hatch" in rows:
            extra = rows["echo"][1] - rows["echo"][0]
            print(
                f"(the echo's CURVE cost, {extra:.1f} ms, on this hatch would make it "
                f"{1 + extra / rows['hatch'][0]:.2f}x)"
            )
        print("target: <= 1.30x")
        probe = sodium_mb_s()
        if probe is not None:
            version, mbs = probe
            floor = 4 * img.nbytes / 1e6 / mbs * 1e3  # encrypt + decrypt, both directions
            print(
                f"libsodium {version} crypto_box: {mbs:.0f} MB/s on one core here, so "
                f"CurveZMQ needs >= {floor:.1f} ms of crypto per 4 MiB round trip"
            )
        if not have_hatch:
            print("hatch: skipped, daemon/weights/hatch_dm.pt is not built")
        a.close()
        b.close()
        keys = {"server_key": str(curve_dir / "server.key"), "client_key": str(sec)}
        compression(plain, secure, keys, img, quick)
    finally:
        stop_daemon(plain)
        stop_daemon(secure)
    shaped_link(tmp, curve_dir, sec, line_canvas(), quick)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--full", action="store_true", help="more requests per level (slower)")
    ap.add_argument("--only", choices=["batching", "curve"], default=None)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="dhi-bench-studio-"))
    t0 = time.perf_counter()
    if args.only in (None, "batching"):
        batching(tmp, not args.full)
    if args.only in (None, "curve"):
        curve(tmp, not args.full)
    print(f"\n({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
