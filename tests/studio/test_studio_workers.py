"""Worker processes: batching correctness, kill -9 mid-job, cancel, and memory recycling."""

from __future__ import annotations

import os
import signal
import threading
import time

import cv2
import numpy as np
import pytest
import zmq
from studio_harness import concurrent_calls

from daemon.client import Client, DHIError, Progress
from daemon.weights import WEIGHTS_DIR

SIZE = (96, 80)


@pytest.fixture(scope="module")
def procd(tmp_path_factory):
    """A daemon with one worker process for the isolated `bench_net` op, batching on."""
    from daemon_harness import start_daemon, stop_daemon

    d = start_daemon(
        tmp_path_factory.mktemp("procs"),
        *("--workers", "2", "--procs", "1", "--max-batch", "8", "--max-wait-ms", "100"),
    )
    yield d
    stop_daemon(d)


def image(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (*SIZE, 3), dtype=np.uint8)


def worker_info(endpoint: str, timeout: float = 180.0, restarts: int = 0) -> dict:
    """Wait until the worker is up (after `restarts` restarts) and return its stats."""
    deadline = time.monotonic() + timeout
    with Client(endpoint) as c:
        while time.monotonic() < deadline:
            w = c.stats()["workers"][0]
            if w["alive"] and w["ready"] and w["restarts"] >= restarts:
                return w
            time.sleep(0.2)
    raise AssertionError(f"worker not ready: {w}")


def test_batched_results_equal_unbatched(procd):
    worker_info(procd.endpoint)
    seeds = list(range(6))
    batched: dict[int, dict] = {}
    lock = threading.Lock()
    go = threading.Barrier(len(seeds))

    def artist(seed: int) -> None:
        with Client(procd.endpoint, timeout=120) as c:
            c.ensure_connected()
            go.wait(30)
            r = c.call("bench_net", {"seed": seed}, [("image", image(seed))])
            with lock:
                batched[seed] = {"batch": r.result["batch"], "out": r.buffers["response"].copy()}

    threads = [threading.Thread(target=artist, args=(s,)) for s in seeds]
    for t in threads:
        t.start()
    for t in threads:
        t.join(180)
    assert len(batched) == len(seeds)
    assert max(b["batch"] for b in batched.values()) > 1, "no request was batched"
    with Client(procd.endpoint, timeout=120) as c:
        for seed in seeds:  # one at a time: every batch holds one request
            r = c.call("bench_net", {"seed": seed}, [("image", image(seed))])
            assert r.result["batch"] == 1
            alone = r.buffers["response"]
            assert alone.shape == (*SIZE, 1) and alone.dtype == np.float32
            # Tolerance: fp32 convolutions of a batch may sum in another order.
            np.testing.assert_allclose(batched[seed]["out"], alone, rtol=0, atol=1e-5)
    # The per-request noise seed matters, so batching really kept each request's own seed.
    assert not np.allclose(batched[0]["out"], batched[1]["out"], atol=1e-3)
    with Client(procd.endpoint) as c:
        s = c.stats()
    sizes = {int(k) for k in s["ops"]["bench_net"]["batches"]}
    assert 1 in sizes and max(sizes) > 1


def contour(h: int, w: int, k: int) -> np.ndarray:
    """A box and a circle: something to hatch, a little different for each k."""
    grey = np.full((h, w), 255, np.uint8)
    cv2.rectangle(grey, (w // 3 + k, h // 3), (2 * w // 3, 2 * h // 3), 0, 2)
    cv2.circle(grey, (w // 2, h // 2), h // 6 + k, 0, 2)
    return grey[:, :, None]


LIGHT = {"azimuth": 135.0, "elevation": 40.0, "variant": "dm"}  # DM: it has no masks (below)


def settled_backend_warm_up(endpoint: str, image: np.ndarray, timeout: float = 180.0) -> None:
    """Hatch until the worker's model runs on the backend it will keep. On a cold ONNX cache
    the first request starts the export in the background and torch serves meanwhile; a
    comparison across that switch would compare two backends, not batched and alone."""
    from daemon import onnx_cache

    final = (
        "onnxruntime"
        if onnx_cache.backend_wanted("DHI_HATCH_BACKEND", native_bf16_wins=False) == "onnx"
        else None
    )
    deadline = time.monotonic() + timeout
    with Client(endpoint, timeout=120) as c:
        while True:
            backend = c.call("hatch", {**LIGHT, "seed": 0}, [("image", image)]).result["backend"]
            if final is None or backend == final or time.monotonic() > deadline:
                return
            time.sleep(0.5)


@pytest.mark.skipif(not (WEIGHTS_DIR / "hatch_dm.pt").exists(), reason="no hatch_dm weights")
def test_batched_hatch_equals_unbatched(procd):
    """Concurrent `hatch` requests of different canvas sizes share one forward pass (their
    frames have the same working size), each keeps its own seed's noise and texture
    window, and a bad request in the batch gets its own error without spoiling the rest.
    Tolerance: the alpha of every layer pixel within 1 of 255 (uint8 rounding of float
    sums that a batched convolution may order differently); measured here: equal."""
    worker_info(procd.endpoint)
    jobs = {k: ({**LIGHT, "seed": k}, contour(160 + 16 * k, 144, k)) for k in range(5)}
    jobs[9] = ({**LIGHT, "masks": True}, contour(128, 128, 0))  # DM has no masks: bad input
    settled_backend_warm_up(procd.endpoint, jobs[0][1])
    got = concurrent_calls(
        procd.endpoint,
        "hatch",
        jobs,
        120,
        lambda r: (r.result, np.asarray(r.buffers["layer"]).copy()),
    )
    assert isinstance(got[9], DHIError) and got[9].code == "bad_input", got[9]
    assert "masks" in got[9].message
    batched = {k: v for k, v in got.items() if k != 9}
    assert all(isinstance(v, tuple) for v in batched.values()), batched
    assert max(r["batch"] for r, _ in batched.values()) > 1, "no hatch request was batched"
    with Client(procd.endpoint, timeout=120) as c:
        for k, (result, layer) in batched.items():
            args, img = jobs[k]
            r = c.call("hatch", args, [("image", img)])  # alone: a batch of one
            assert r.result["batch"] == 1 and r.result["backend"] == result["backend"]
            alone = np.asarray(r.buffers["layer"])
            assert alone.shape == layer.shape == (img.shape[0], img.shape[1], 4)
            diff = np.abs(alone.astype(int) - layer.astype(int))
            assert diff.max() <= 1, (k, diff.max())
            assert alone[:, :, 3].any()
        # The seed matters (texture window, noise), so the batch really kept each one's own.
        other = c.call("hatch", {**LIGHT, "seed": 1}, [("image", jobs[0][1])])
        assert not np.array_equal(np.asarray(other.buffers["layer"]), batched[0][1])
        assert max(int(n) for n in c.stats()["ops"]["hatch"]["batches"]) > 1


def test_bad_input_is_answered_before_queueing(procd):
    with Client(procd.endpoint) as c, pytest.raises(DHIError) as err:
        c.call("bench_net", {"seed": -1}, [("image", image(0))])
    assert err.value.code == "bad_input" and "seed" in err.value.message


def _held_job(c: Client, rid: str) -> None:
    c.ensure_connected()
    c.send("bench_net", {"hold": 20}, [("image", image(0))], rid=rid)
    event = next(c.events(rid, timeout=120))
    assert isinstance(event, Progress) and event.stage == "holding"


def test_cancel_reaches_the_worker(procd):
    worker_info(procd.endpoint)
    with Client(procd.endpoint) as c:
        _held_job(c, "held-cancel")
        t0 = time.monotonic()
        c.cancel("held-cancel")
        with pytest.raises(DHIError) as err:
            list(c.events("held-cancel", timeout=10))
        assert err.value.code == "cancelled" and time.monotonic() - t0 < 5


def test_kill_9_mid_job_gives_internal_error_and_worker_comes_back(procd):
    w = worker_info(procd.endpoint)
    before = w["restarts"]
    with Client(procd.endpoint, timeout=120) as c:
        _held_job(c, "doomed-held")
        os.kill(w["pid"], signal.SIGKILL)
        t0 = time.monotonic()
        with pytest.raises(DHIError) as err:
            list(c.events("doomed-held", timeout=10))
        assert time.monotonic() - t0 < 5
        assert err.value.code == "internal"
        assert "SIGKILL" in err.value.message and str(w["pid"]) in err.value.message
        again = worker_info(procd.endpoint, restarts=before + 1)
        assert again["pid"] != w["pid"]
        r = c.call("bench_net", {"seed": 7}, [("image", image(7))])
        assert r.buffers["response"].shape == (*SIZE, 1)
    assert procd.alive()
    assert "restarting worker" in procd.log()


@pytest.mark.slow
def test_worker_over_memory_cap_is_recycled_between_jobs():
    from daemon import ops
    from daemon.workers import WorkerProcess

    ops.load_all()
    w = WorkerProcess(0, zmq.Context.instance(), "cpu", memory_cap_mb=50)
    try:
        w.start()
        first_pid = w.pid
        job = ops.Job("j1", "bench_net", {"seed": 1}, {"image": image(1)})
        finals = []
        w.run([job], lambda i, frames, final: finals.append(final) if final else None)
        assert finals == [True]
        w.recycle_if_over_cap()  # a torch worker holds far more than 50 MB
        assert w.recycled == 1 and w.pid != first_pid and w.alive()
    finally:
        w.stop()
