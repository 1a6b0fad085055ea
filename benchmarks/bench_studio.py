"""Studio mode under load: throughput and latency with batching off vs on, and CURVE cost.

1. `bench_net` (the fixed 4-layer CNN, run in a worker process) on 128x128 images from 1, 4,
   16 and 32 concurrent clients, each a closed loop of requests: requests/s, p50 and p99
   latency. Two daemons in the same run, one after the other: `--max-batch 1` (batching off,
   the baseline) and `--max-batch 8 --max-wait-ms 5` (on). CPU, `--device cpu`.
2. A 1024x1024 RGBA image round trip (`echo`) through a plain-TCP daemon and a CURVE daemon
   on loopback, interleaved; the target is CURVE <= 1.3x plain.

    python benchmarks/bench_studio.py [--full] [--only batching|curve]

CURVE encrypts every byte (XSalsa20-Poly1305, in libzmq's I/O threads), so for a 4 MiB
payload the ratio is bound by the CPU's crypto throughput, not by DHI; the table also gives
the absolute cost in milliseconds, to set against a hatching job's compute.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from daemon_harness import start_daemon, stop_daemon  # noqa: E402

from daemon import security  # noqa: E402
from daemon.client import Client  # noqa: E402

LEVELS = (1, 4, 16, 32)


def wait_worker(endpoint: str, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    with Client(endpoint) as c:
        while time.monotonic() < deadline:
            workers = c.stats()["workers"]
            if workers and workers[0]["ready"]:
                return
            time.sleep(0.2)
    raise RuntimeError("the worker process did not come up")


def load(endpoint: str, clients: int, per_client: int, img: np.ndarray) -> dict[str, float]:
    latencies: list[float] = []
    lock = threading.Lock()
    go = threading.Barrier(clients)

    def artist(k: int) -> None:
        with Client(endpoint, timeout=300) as c:
            c.ensure_connected()
            go.wait()
            for i in range(per_client):
                t0 = time.perf_counter()
                c.call("bench_net", {"seed": k * 1000 + i}, [("image", img)], busy_retries=1000)
                with lock:
                    latencies.append(time.perf_counter() - t0)

    threads = [threading.Thread(target=artist, args=(k,)) for k in range(clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    p50, p99 = np.percentile(np.asarray(latencies) * 1000, [50, 99])
    return {"rps": len(latencies) / wall, "p50": p50, "p99": p99, "n": len(latencies)}


def batching(tmp: Path, quick: bool) -> None:
    img = np.random.default_rng(0).integers(0, 255, (128, 128, 3), dtype=np.uint8)
    total = 24 if quick else 96  # requests per level
    results: dict[str, dict[int, dict[str, float]]] = {}
    for label, extra in (
        ("off", ("--max-batch", "1")),
        ("on", ("--max-batch", "8", "--max-wait-ms", "5")),
    ):
        d = start_daemon(
            tmp,
            *("--procs", "1", "--device", "cpu", *extra),
            *("--max-jobs-per-client", "8", "--max-jobs-total", "64"),
        )
        try:
            wait_worker(d.endpoint)
            load(d.endpoint, 2, 4, img)  # warm-up
            results[label] = {k: load(d.endpoint, k, max(2, total // k), img) for k in LEVELS}
            with Client(d.endpoint) as c:
                mean_batch = c.stats()["ops"]["bench_net"]["mean_batch"]
            results[label]["mean_batch"] = mean_batch  # type: ignore[assignment]
        finally:
            stop_daemon(d)
    print("bench_net 128x128 (4-layer CNN, 1 worker process, CPU), closed-loop clients")
    print(
        f"{'clients':<9}{'off req/s':>10}{'p50 ms':>9}{'p99 ms':>9}"
        f"{'on req/s':>10}{'p50 ms':>9}{'p99 ms':>9}{'on/off':>8}"
    )
    for k in LEVELS:
        off, on = results["off"][k], results["on"][k]
        print(
            f"{k:<9}{off['rps']:>10.1f}{off['p50']:>9.1f}{off['p99']:>9.1f}"
            f"{on['rps']:>10.1f}{on['p50']:>9.1f}{on['p99']:>9.1f}{on['rps'] / off['rps']:>7.2f}x"
        )
    print(f"mean batch size with batching on: {results['on']['mean_batch']}")


def median_ms(fn, n: int) -> float:
    for _ in range(2):
        fn()
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def curve(tmp: Path, quick: bool) -> None:
    img = np.random.default_rng(0).integers(0, 255, (1024, 1024, 4), dtype=np.uint8)
    curve_dir = tmp / "curve"
    security.new_keypair(curve_dir, "server")
    pub, sec = security.new_keypair(tmp / "client", "bench")
    security.authorise(pub, curve_dir)
    plain = start_daemon(tmp, "--procs", "0")
    secure = start_daemon(tmp, "--procs", "0", "--curve-dir", str(curve_dir))
    try:
        a = Client(plain.endpoint)
        b = Client(secure.endpoint, server_key=str(curve_dir / "server.key"), client_key=str(sec))
        a.ensure_connected()
        b.ensure_connected()

        def rt(c: Client):
            def go() -> None:
                assert c.call("echo", {}, [("image", img)]).buffers["image"].shape == img.shape

            return go

        n = 8 if quick else 20
        plain_ms, curve_ms = [], []
        for _ in range(4):  # interleaved, so load from elsewhere hits both alike
            plain_ms.append(median_ms(rt(a), n // 4 + 1))
            curve_ms.append(median_ms(rt(b), n // 4 + 1))
        p, s = statistics.median(plain_ms), statistics.median(curve_ms)
        print("\n1024x1024 RGBA round trip (4 MiB each way) through the daemon, loopback")
        print(f"{'transport':<26}{'ms':>10}{'ratio':>10}{'+ms':>10}")
        print(f"{'plain TCP (NULL)':<26}{p:>10.2f}{1.0:>10.2f}{0.0:>10.2f}")
        print(f"{'CURVE (CurveZMQ)':<26}{s:>10.2f}{s / p:>10.2f}{s - p:>10.2f}   (target <= 1.3)")
        mb = 2 * img.nbytes / 1e6
        print(f"CURVE throughput: {mb / (s / 1e3):.0f} MB/s of payload (both directions)")
        a.close()
        b.close()
    finally:
        stop_daemon(plain)
        stop_daemon(secure)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--full", action="store_true", help="more requests per level (slower)")
    ap.add_argument("--only", choices=["batching", "curve"], default=None)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="dhi-bench-studio-"))
    if args.only in (None, "batching"):
        batching(tmp, not args.full)
    if args.only in (None, "curve"):
        curve(tmp, not args.full)


if __name__ == "__main__":
    main()
