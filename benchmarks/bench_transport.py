"""Transport overhead: a 1024x1024 RGBA image through the DHI daemon vs a raw pyzmq echo.

Both servers run as separate processes in the same run, over tcp loopback:
- baseline: a bare ROUTER that sends every message straight back (no parsing, no copies),
- DHI: the real daemon (`dhi serve`), whose `echo` operation parses and validates the
  request and returns the image it was sent (from the received memory, without copies).
The worker-pool hop that every real operation adds is measured apart: `sleep 0` against `ping`.
Also `ping` requests per second from 1, 4 and 16 concurrent clients.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zmq

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from daemon_harness import free_port, start_daemon, stop_daemon  # noqa: E402

from daemon.client import Client  # noqa: E402

RAW_ECHO = """
import sys, zmq
sock = zmq.Context().socket(zmq.ROUTER)
sock.bind(sys.argv[1])
print("ready", flush=True)
while True:
    sock.send_multipart(sock.recv_multipart(copy=False), copy=False)
"""


def median_ms(fn: Callable[[], None], n: int) -> float:
    for _ in range(3):
        fn()  # warm-up
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def main(n: int = 40) -> None:
    img = np.random.default_rng(0).integers(0, 255, (1024, 1024, 4), dtype=np.uint8)
    raw_ep = f"tcp://127.0.0.1:{free_port()}"
    raw_proc = subprocess.Popen([sys.executable, "-c", RAW_ECHO, raw_ep], stdout=subprocess.PIPE)
    assert raw_proc.stdout is not None and raw_proc.stdout.readline().strip() == b"ready"
    daemon = start_daemon(Path(tempfile.mkdtemp(prefix="dhi-bench-")), "--workers", "2")
    try:
        raw = zmq.Context.instance().socket(zmq.DEALER)
        raw.connect(raw_ep)
        payload = [b'{"id":"x"}', memoryview(img).cast("B")]

        def raw_rt() -> None:
            raw.send_multipart(payload, copy=False)
            frames = raw.recv_multipart(copy=False)
            assert np.frombuffer(frames[1].buffer, np.uint8).size == img.size

        client = Client(daemon.endpoint)
        client.ensure_connected()

        def dhi_rt() -> None:
            reply = client.call("echo", {}, [("image", img)])
            assert reply.buffers["image"].shape == img.shape

        # Interleave the two so that load from elsewhere hits both alike.
        raw_ms, dhi_ms = [], []
        for _ in range(4):
            raw_ms.append(median_ms(raw_rt, n // 4))
            dhi_ms.append(median_ms(dhi_rt, n // 4))
        r, d = statistics.median(raw_ms), statistics.median(dhi_ms)
        print(f"1024x1024 RGBA round trip (4 MiB each way), median of {n}, separate processes")
        print(f"{'path':<30}{'ms':>10}{'ratio':>10}")
        print(f"{'raw pyzmq DEALER/ROUTER echo':<30}{r:>10.2f}{1.0:>10.2f}")
        print(f"{'DHI daemon, echo op':<30}{d:>10.2f}{d / r:>10.2f}   (target <= 1.3)")

        ping_ms = median_ms(lambda: client.call("ping"), n)
        pool_ms = median_ms(lambda: client.call("sleep", {"seconds": 0}), n)
        print(f"\n{'small request':<30}{'ms':>10}{'ratio':>10}")
        print(f"{'ping (socket loop)':<30}{ping_ms:>10.3f}{1.0:>10.2f}")
        print(f"{'sleep 0 (worker pool)':<30}{pool_ms:>10.3f}{pool_ms / ping_ms:>10.2f}")

        print("\nping throughput against the daemon")
        print(f"{'clients':<10}{'requests/s':>12}")
        for k in (1, 4, 16):
            per = 800 // k
            counts: list[int] = []

            def worker(per: int = per, counts: list[int] = counts) -> None:
                with Client(daemon.endpoint) as c:
                    c.ensure_connected()
                    ids = [c.send("ping") for _ in range(per)]
                    for rid in ids:
                        list(c.events(rid))
                    counts.append(per)

            threads = [threading.Thread(target=worker) for _ in range(k)]
            t0 = time.perf_counter()
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            print(f"{k:<10}{sum(counts) / (time.perf_counter() - t0):>12.0f}")
        client.close()
        raw.close(linger=0)
    finally:
        raw_proc.kill()
        stop_daemon(daemon)


if __name__ == "__main__":
    main()
