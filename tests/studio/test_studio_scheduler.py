"""Fair queues, bounded admission (`busy` + retry-after), stats, failover and --device."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from studio_harness import rss_mb, run_dhi, run_serve

from daemon import ops
from daemon.client import Client, DaemonUnavailable, DHIError, Reply
from daemon.scheduler import Busy, FairQueue, Scheduler, Task


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    """One daemon for this module: in-process lanes, generous per-client, bounded total."""
    from daemon_harness import start_daemon, stop_daemon

    d = start_daemon(
        tmp_path_factory.mktemp("studio"),
        *("--workers", "2", "--procs", "0", "--device", "auto"),
        *("--max-jobs-per-client", "60", "--max-jobs-total", "64"),
    )
    yield d
    stop_daemon(d)


# ---- the queue on its own -------------------------------------------------------------------


def _task(owner: str, rid: str, op: ops.Operation, key=None) -> Task:
    return Task(ops.Job(rid, op.name, {}, {}), op, owner.encode(), owner, key)


OP = ops.Operation("t", "test op", lambda job: ops.Result({}))
OTHER = ops.Operation("u", "another op", lambda job: ops.Result({}))


def test_round_robin_across_clients():
    q = FairQueue("t")
    for i in range(5):
        q.put(_task("a", f"a{i}", OP))
    q.put(_task("b", "b0", OP))
    q.put(_task("c", "c0", OP))
    order = [q.take(0)[0].job.id for _ in range(7)]
    assert order == ["a0", "b0", "c0", "a1", "a2", "a3", "a4"]
    assert q.take(0) == [] and q.depth() == 0


def test_batches_take_compatible_heads_round_robin():
    q = FairQueue("t", max_batch=3, max_wait=0.0)
    q.put(_task("a", "a0", OP, key=(8, 8)))
    q.put(_task("a", "a1", OP, key=(8, 8)))
    q.put(_task("b", "b0", OP, key=(16, 16)))  # another size: not in a's batch
    q.put(_task("c", "c0", OTHER, key=(8, 8)))  # another op: never batched with t
    q.put(_task("d", "d0", OP, key=(8, 8)))
    first = [t.job.id for t in q.take(0)]
    assert first == ["a0", "d0", "a1"]
    assert [t.job.id for t in q.take(0)] == ["b0"]
    assert [t.job.id for t in q.take(0)] == ["c0"]


def test_batch_waits_for_late_arrivals():
    q = FairQueue("t", max_batch=4, max_wait=0.5)
    q.put(_task("a", "a0", OP, key=1))
    threading.Timer(0.05, lambda: q.put(_task("b", "b0", OP, key=1))).start()
    t0 = time.monotonic()
    batch = q.take(0)
    assert [t.job.id for t in batch] == ["a0", "b0"]
    assert time.monotonic() - t0 >= 0.05


def test_remove_and_close():
    q = FairQueue("t")
    for i in range(3):
        q.put(_task("a", f"a{i}", OP))
    gone = q.remove(lambda t: t.job.id == "a1")
    assert [t.job.id for t in gone] == ["a1"] and q.depth() == 2
    assert {t.job.id for t in q.close()} == {"a0", "a2"}
    assert q.take(0) == []


def test_admission_bounds_give_busy_with_hint():
    s = Scheduler(max_per_client=2, max_total=3, slots=1)
    s.admit(_task("a", "1", OP))
    s.admit(_task("a", "2", OP))
    with pytest.raises(Busy) as err:
        s.admit(_task("a", "3", OP))
    assert err.value.scope == "client" and err.value.retry_after > 0
    s.admit(_task("b", "1", OP))
    with pytest.raises(Busy) as err:
        s.admit(_task("c", "1", OP))
    assert err.value.scope == "daemon" and "limit 3" in err.value.message
    s.done(_task("a", "1", OP), 0.1)
    s.admit(_task("c", "1", OP))


# ---- the real daemon ---------------------------------------------------------------------


def test_fairness_one_job_is_not_stuck_behind_fifty(studio):
    a, b = Client(studio.endpoint), Client(studio.endpoint)
    a.ensure_connected()
    b.ensure_connected()
    done_at: dict[str, float] = {}
    ids = [a.send("sleep", {"seconds": 0.2}, rid=f"a{i}") for i in range(50)]
    a.call("ping")  # answered after the daemon has admitted all 50 (one connection is ordered)

    def collect_a() -> None:
        for rid in ids[:12]:
            list(a.events(rid, timeout=30))
            done_at[rid] = time.monotonic()

    t = threading.Thread(target=collect_a)
    t.start()
    reply = b.call("sleep", {"seconds": 0.2}, timeout=30)
    done_at["b"] = time.monotonic()
    t.join(60)
    a.close()  # cancels A's remaining jobs
    b.close()
    assert reply.result == {"slept": 0.2}
    finished_before_b = sorted(r for r in ids if done_at.get(r, 1e18) < done_at["b"])
    assert done_at["b"] < done_at["a9"], f"B finished after {len(finished_before_b)} of A's jobs"


def test_sixty_four_clients_get_results_or_busy_and_memory_stays_bounded(studio):
    img = np.random.default_rng(2).integers(0, 255, (256, 256, 4), dtype=np.uint8)
    before = rss_mb(studio.proc.pid)
    outcomes: list[str] = []
    problems: list[str] = []
    hints: list[float] = []
    lock = threading.Lock()
    go = threading.Barrier(64)

    def artist(k: int) -> None:
        try:
            with Client(studio.endpoint, timeout=60) as c:
                c.ensure_connected()
                go.wait(30)
                rids = [
                    c.send("sleep", {"seconds": 0.05}, [("image", img)], rid=f"c{k}-{i}")
                    for i in range(3)
                ]
                got_busy = False
                for rid in rids:
                    try:
                        events = list(c.events(rid, timeout=60))
                        assert isinstance(events[-1], Reply) and events[-1].id == rid
                        outcome = "result"
                    except DHIError as exc:
                        if exc.code != "busy":
                            raise
                        outcome = "busy"
                        got_busy = True
                        with lock:
                            hints.append(exc.retry_after)
                    with lock:
                        outcomes.append(outcome)
                if got_busy:  # honouring the hint, a retry gets through
                    c.call("sleep", {"seconds": 0.01}, busy_retries=100)
        except Exception as exc:  # noqa: BLE001
            with lock:
                problems.append(f"client {k}: {exc!r}")

    threads = [threading.Thread(target=artist, args=(k,)) for k in range(64)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not problems, problems[:5]
    assert len(outcomes) == 64 * 3  # none lost
    assert outcomes.count("busy") > 0
    assert hints and all(h is not None and 0 < h <= 30 for h in hints)
    assert studio.alive()
    # Bounded: at most 64 requests (of 256 KiB) were ever held; allow the allocator slack.
    assert rss_mb(studio.proc.pid) - before < 200
    with Client(studio.endpoint) as c:
        s = c.stats()
    assert s["admission"]["jobs"] == 0 and s["jobs_in_flight"] == 0
    assert s["admission"]["peak"] <= 64  # the total bound held: no unbounded queue
    assert s["busy"]["daemon"] >= outcomes.count("busy")


def test_stats_op_and_cli(studio):
    with Client(studio.endpoint) as c:
        for _ in range(3):
            c.call("sleep", {"seconds": 0.01})
        s = c.stats()
    assert s["device"]["device"] == "cpu"  # --device auto without a GPU falls back
    assert s["lanes"] == {"threads": 2, "processes": 0}
    assert s["workers"] == [] and s["worker_restarts"] == 0
    sleep = s["ops"]["sleep"]
    assert sleep["jobs"] >= 3 and sleep["outcomes"]["ok"] >= 3
    assert {"p50_ms", "p90_ms", "p99_ms"} <= set(sleep["latency"])
    assert {"threads", "processes"} == set(s["queues"])
    rc, out = run_dhi("stats", "--endpoint", studio.endpoint)
    assert rc == 0 and "sleep" in out and "p50 ms" in out and "device cpu" in out, out
    assert "falls back to cpu" in studio.log()


def test_endpoint_list_fails_over(studio, tmp_path):
    dead = f"ipc://{tmp_path}/nobody.sock"
    with Client(f"{dead},{studio.endpoint}", connect_timeout=0.5) as c:
        assert c.ping()["protocol"] == 1
        assert c.endpoint == studio.endpoint
    with (
        Client([dead, f"ipc://{tmp_path}/nobody2.sock"], connect_timeout=0.3) as c,
        pytest.raises(DaemonUnavailable) as err,
    ):
        c.ping()
    assert "nobody.sock" in err.value.message and "nobody2.sock" in err.value.message


@pytest.mark.parametrize(
    ("name", "needle"),
    [("cuda", "--device auto"), ("cuda:3", "cuda:3"), ("tpu", "unknown device"), ("", "cpu")],
)
def test_device_resolution(name, needle):
    import torch

    from daemon.device import DeviceError, resolve

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU: the no-GPU errors cannot be seen here")
    if name == "":
        assert resolve("auto") == "cpu" and resolve("cpu") == "cpu"
        return
    with pytest.raises(DeviceError) as err:
        resolve(name)
    assert needle in str(err.value)


def test_unknown_device_on_the_command_line():
    rc, out = run_serve("--bind", "tcp://127.0.0.1:1", "--device", "tpu")
    assert rc == 2 and "unknown device 'tpu'" in out and "Traceback" not in out, out


@pytest.mark.parametrize(("argv", "batch"), [([], 1), (["--max-batch", "8"], 8)])
def test_batching_defaults_off_on_the_cpu(argv, batch):
    """On the CPU a batched forward pass saves almost nothing (docs/studio.md), so batching
    is off unless asked for; on CUDA the default is studio_cli.DEFAULT_GPU_BATCH."""
    import argparse

    from daemon.studio_cli import add_serve_args, serve_options

    parser = argparse.ArgumentParser()
    add_serve_args(parser)
    parser.add_argument("--log-level", default="info")
    options = serve_options(parser.parse_args(["--device", "cpu", *argv]))
    assert options.device == "cpu" and options.max_batch == batch
