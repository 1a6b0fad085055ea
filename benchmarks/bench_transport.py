"""Transport overhead: a 1024x1024 RGBA image through the DHI daemon vs a raw pyzmq echo.

Both servers run as separate processes in the same run, over tcp loopback:
- baseline: a bare ROUTER that sends every message straight back (no parsing, no copies),
- DHI: the real daemon (`dhi serve`), whose `echo` operation parses and validates the
  request and returns the image it was sent (from the received memory, without copies).
The worker-pool hop that every real operation adds is measured apart: `sleep 0` against `ping`.
Also `ping` requests per second from 1, 4 and 16 concurrent clients, and the socket loop's
responsiveness while another client uploads compressed 4096x4096 RGBA canvases: ping round
trips idle and during the uploads, beside the time one upload takes to decode (what the loop
would stall for, per upload, if it decoded them itself).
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
        loop_during_uploads(daemon.endpoint, client)
        client.close()
        raw.close(linger=0)
    finally:
        raw_proc.kill()
        stop_daemon(daemon)


UPLOADER = """
import sys, time
import numpy as np
from daemon.client import Client
canvas = np.load(sys.argv[2])
end = time.monotonic() + float(sys.argv[3])
n = 0
with Client(sys.argv[1], compress="zlib") as up:
    while time.monotonic() < end:  # `sleep 0` is a queued op: its buffers decode first
        up.call("sleep", {"seconds": 0}, [("canvas", canvas)])
        n += 1
print(n)
"""


def loop_during_uploads(endpoint: str, client: Client, seconds: float = 8.0) -> None:
    """Ping round trips idle, then while another process streams compressed uploads."""
    import cv2

    from daemon.protocol import compress_frame, decompress_frame

    canvas = np.full((4096, 4096, 4), 255, np.uint8)
    rng = np.random.default_rng(1)
    for _ in range(300):  # a dense line drawing: compresses about 10:1
        pts = rng.integers(0, 4096, (6, 2)).astype(np.int32)
        cv2.polylines(canvas, [pts], False, (0, 0, 0, 255), 3, cv2.LINE_AA)
    stream = compress_frame("zlib", canvas)
    assert stream is not None
    decode_ms = median_ms(lambda: decompress_frame("zlib", stream, canvas.nbytes, "canvas"), 5)

    def pings(duration: float) -> list[float]:
        out, end = [], time.perf_counter() + duration
        while time.perf_counter() < end:
            t0 = time.perf_counter()
            client.call("ping")
            out.append(1e3 * (time.perf_counter() - t0))
            time.sleep(0.002)
        return out

    idle = pings(seconds / 2)
    with tempfile.TemporaryDirectory() as tmp:
        np.save(Path(tmp) / "canvas.npy", canvas)
        up = subprocess.Popen(
            [sys.executable, "-c", UPLOADER, endpoint, str(Path(tmp) / "canvas.npy"), str(seconds)],
            stdout=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        time.sleep(1.0)  # its start-up and first upload
        busy = pings(seconds - 1.5)
        uploads = up.communicate(timeout=120)[0].strip()

    def q(v: list[float], f: float) -> float:
        return float(np.quantile(v, f))

    print(
        f"\nsocket loop while another process uploads compressed 4096x4096 RGBA canvases "
        f"({len(stream) / 1e6:.1f} MB zlib each; {uploads} uploads in {seconds:.0f} s)"
    )
    print(f"one upload decodes in {decode_ms:.1f} ms (in this process, median of 5)")
    # A stalled loop answers one ping late, not many: percentiles hide it, so also show the
    # share of the window spent waiting on pings slower than 10x the idle median.
    slow = 10 * q(idle, 0.5)
    print(f"{'ping round trip':<16}{'p50 ms':>8}{'mean ms':>9}{'max ms':>9}{'time stalled':>14}")
    for name, v in (("idle", idle), ("during uploads", busy)):
        stalled = sum(x for x in v if x > slow) / (sum(v) + 2.0 * len(v))  # + the 2 ms gaps
        print(f"{name:<16}{q(v, 0.5):>8.2f}{np.mean(v):>9.2f}{max(v):>9.1f}{stalled:>13.0%}")
    print(f"worst ping during uploads / one decode: {max(busy) / decode_ms:.2f}")


if __name__ == "__main__":
    main()
