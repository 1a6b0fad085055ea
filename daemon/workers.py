"""Where jobs run: `execute` (one job or a batch, in this process) and supervised worker
processes for the ops registered with `isolate=True` (model inference).

A worker is `python -m daemon.workers ENDPOINT`, connected to its supervisor by a private
PAIR socket over ipc (in a 0700 temporary folder). The two speak protocol v1 framing, so
nothing is pickled:

    supervisor -> worker  {"run": [header, ...]} + every header's buffer frames, in order
                          {"cancel": wid}        {"exit": true}
    worker -> supervisor  {"ready": {...}} once, then v1 progress/result/error replies,
                          one final reply per job, with the supervisor's job ids (wid)

The supervisor restarts a worker that dies (crash, OOM kill, `kill -9`) and answers its
in-flight jobs with an `internal` error naming the failure, at once. After each batch it
reads the worker's resident memory and recycles a worker over the cap.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zmq

from daemon import ops
from daemon.protocol import (
    Limits,
    ProtocolError,
    build_error,
    build_result,
    dumps,
    parse_request,
)

log = logging.getLogger("dhi.workers")

START_TIMEOUT = 180.0  # seconds for a worker to import torch, load its models and warm up
POLL_S = 0.1  # how often a waiting supervisor checks that its worker is still alive


# ---- running handlers (shared by the daemon's threads and the worker processes) -----------


def _error_frames(job: ops.Job, exc: BaseException) -> list[Any]:
    if isinstance(exc, ProtocolError):
        return build_error(job.id, exc.code, exc.message)
    if isinstance(exc, MemoryError):
        return build_error(job.id, "too_large", "the job ran out of memory; send a smaller image")
    log.error(
        "job failed",
        exc_info=(type(exc), exc, exc.__traceback__),
        extra={"id": job.id, "op": job.op},
    )
    return build_error(job.id, "internal", f"{job.op} failed: {type(exc).__name__}: {exc}")


def run_one(operation: ops.Operation, job: ops.Job) -> list[Any]:
    """The final reply frames of one job (a result or the error it raised)."""
    try:
        job.check_cancelled()
        out = operation.handler(job)
        job.check_cancelled()
        return build_result(job.id, out.result, out.buffers)
    except Exception as exc:  # noqa: BLE001 - every failure becomes an error reply
        return _error_frames(job, exc)


def execute(operation: ops.Operation, jobs: list[ops.Job]) -> list[list[Any]]:
    """Final reply frames for each job, through the op's batch hook when there are several.

    A batch hook returns one Result (or ProtocolError) per job. If it raises instead, the
    jobs are run one by one, so one bad job cannot spoil its batch-mates' results."""
    live = [j for j in jobs if not j.cancelled]
    if operation.batch is None or len(live) < 2:
        return [run_one(operation, j) for j in jobs]
    try:
        outs = operation.batch(live)
        if len(outs) != len(live):
            raise RuntimeError(f"batch hook returned {len(outs)} results for {len(live)} jobs")
    except Exception:  # noqa: BLE001
        log.exception("batch failed; running its jobs singly", extra={"op": operation.name})
        return [run_one(operation, j) for j in jobs]
    by_job = dict(zip((id(j) for j in live), outs, strict=True))
    frames: list[list[Any]] = []
    for job in jobs:
        out = by_job.get(id(job))
        if out is None or job.cancelled:
            frames.append(build_error(job.id, "cancelled", job.cancel_reason))
        elif isinstance(out, BaseException):
            frames.append(_error_frames(job, out))
        else:
            frames.append(build_result(job.id, out.result, out.buffers))
    return frames


# ---- the supervisor side ------------------------------------------------------------------


def rss_bytes(pid: int) -> int | None:
    """Resident memory of a process (Linux /proc), None where unknown."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        return None
    return None


def describe_exit(code: int | None) -> str:
    if code is None:
        return "stopped answering"
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with status {code}"


class WorkerFailed(Exception):
    pass


@dataclass
class InFlight:
    wid: str
    job: ops.Job
    cancel_sent: bool = False


# (task index, reply frames with the job's own id, final?) -> None
OnReply = Callable[[int, list[Any], bool], None]


class WorkerProcess:
    """One supervised worker process and the PAIR socket to it (owned by one thread)."""

    def __init__(
        self,
        index: int,
        ctx: zmq.Context,
        device: str,
        memory_cap_mb: int,
        log_level: str = "info",
        folder: Path | None = None,
        limits: Limits | None = None,
    ) -> None:
        self.index = index
        self.limits = limits or Limits()
        self.ctx = ctx
        self.device = device
        self.memory_cap = memory_cap_mb * 1024 * 1024 if memory_cap_mb > 0 else 0
        self.log_level = log_level
        self.folder = folder or Path(tempfile.mkdtemp(prefix="dhi-workers-"))
        self.proc: subprocess.Popen | None = None
        self.sock: zmq.Socket | None = None
        self.generation = 0
        self.restarts = 0  # after a crash or kill
        self.recycled = 0  # after going over the memory cap
        self.jobs = 0
        self.last_rss: int | None = None
        self.ready: dict[str, Any] = {}
        self.is_ready = False  # started and answered "ready"
        self._seq = 0

    # ---- lifecycle --------------------------------------------------------------------

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def start(self, stop: Callable[[], bool] = lambda: False) -> None:
        self.generation += 1
        endpoint = f"ipc://{self.folder}/w{self.index}-{self.generation}.sock"
        sock = self.ctx.socket(zmq.PAIR)
        sock.setsockopt(zmq.LINGER, 0)
        sock.bind(endpoint)
        self.sock = sock
        env = {
            **os.environ,
            "DHI_DEVICE": self.device,
            "DHI_WORKER_INDEX": str(self.index),
            "DHI_LIMITS": json.dumps(self.limits.as_dict()),
            "DHI_SUPERVISOR_PID": str(os.getpid()),
        }
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "daemon.workers", endpoint, self.log_level],
            stdin=subprocess.DEVNULL,
            stdout=sys.stderr.fileno(),  # the worker's logs join the daemon's, on stderr
            env=env,
        )
        deadline = time.monotonic() + START_TIMEOUT
        while time.monotonic() < deadline and not stop():
            if sock.poll(int(POLL_S * 1000)):
                header = json.loads(sock.recv_multipart()[0])
                if "ready" in header:
                    self.ready = header["ready"]
                    self.is_ready = True
                    log.info(
                        "worker ready",
                        extra={"worker": self.index, "pid": self.pid, **self.ready},
                    )
                    return
            if not self.alive():
                raise WorkerFailed(
                    f"worker {self.index} (pid {self.pid}) "
                    f"{describe_exit(self.proc.returncode)} while starting; see the log above"
                )
        self.kill()
        if stop():
            raise WorkerFailed(f"worker {self.index}: the daemon is shutting down")
        raise WorkerFailed(f"worker {self.index} did not start within {START_TIMEOUT:g} s")

    def kill(self) -> None:
        self.is_ready = False
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(5)
        self._close_socket()

    def stop(self, grace: float = 3.0) -> None:
        """Ask the worker to exit; kill it if it does not within `grace` seconds."""
        if self.sock is not None and self.alive():
            with contextlib.suppress(zmq.ZMQError):
                self.sock.send(dumps({"exit": True}), zmq.NOBLOCK)
            with contextlib.suppress(subprocess.TimeoutExpired):
                assert self.proc is not None
                self.proc.wait(grace)
        self.kill()

    def _close_socket(self) -> None:
        if self.sock is not None:
            self.sock.close(linger=0)
            self.sock = None

    def restart(self, why: str, stop: Callable[[], bool] = lambda: False) -> None:
        log.warning("restarting worker", extra={"worker": self.index, "pid": self.pid, "why": why})
        self.kill()
        self.restarts += 1
        self.start(stop)

    def recycle_if_over_cap(self, stop: Callable[[], bool] = lambda: False) -> None:
        """Between jobs: a worker over its memory cap is replaced by a fresh one."""
        self.last_rss = rss_bytes(self.pid) if self.pid else None
        if self.memory_cap and self.last_rss and self.last_rss > self.memory_cap:
            log.warning(
                "worker over its memory cap, recycling",
                extra={
                    "worker": self.index,
                    "pid": self.pid,
                    "rss_mb": self.last_rss // (1 << 20),
                    "cap_mb": self.memory_cap // (1 << 20),
                },
            )
            self.stop()
            self.recycled += 1
            self.start(stop)

    # ---- running a batch --------------------------------------------------------------

    def run(self, jobs: list[ops.Job], on_reply: OnReply) -> None:
        """Send a batch and forward its replies; every job gets exactly one final reply."""
        if not self.alive() or self.sock is None:
            raise WorkerFailed(f"worker {self.index} is not running")
        flights: dict[str, tuple[int, InFlight]] = {}
        headers: list[dict[str, Any]] = []
        frames: list[Any] = []
        for i, job in enumerate(jobs):
            self._seq += 1
            wid = f"{self.generation}-{self._seq}"
            flights[wid] = (i, InFlight(wid, job))
            specs = []
            for name, arr in job.buffers.items():
                specs.append({"name": name, "dtype": str(arr.dtype), "shape": list(arr.shape)})
                frames.append(memoryview(arr).cast("B") if arr.flags.c_contiguous else arr.copy())
            headers.append({"dhi": 1, "id": wid, "op": job.op, "args": job.args, "buffers": specs})
        self.sock.send_multipart([dumps({"run": headers}), *frames], copy=False)
        self.jobs += len(jobs)
        while flights:
            if not self.sock.poll(int(POLL_S * 1000)):
                if not self.alive():
                    assert self.proc is not None
                    what = describe_exit(self.proc.returncode)
                    for i, flight in flights.values():
                        on_reply(
                            i,
                            build_error(
                                flight.job.id,
                                "internal",
                                f"the worker process running {flight.job.op} (pid {self.pid}) "
                                f"{what} mid-job; it is being restarted, so retry the request",
                            ),
                            True,
                        )
                    raise WorkerFailed(f"worker {self.index} (pid {self.pid}) {what}")
                self._forward_cancels(flights)
                continue
            reply = self.sock.recv_multipart(copy=False)
            header = json.loads(bytes(reply[0].buffer))
            entry = flights.get(header.get("id"))
            if entry is None:
                continue
            i, flight = entry
            final = header.get("event") != "progress"
            header["id"] = flight.job.id  # back to the client's own request id
            on_reply(i, [dumps(header), *reply[1:]], final)
            if final:
                del flights[flight.wid]
            self._forward_cancels(flights)

    def _forward_cancels(self, flights: dict[str, tuple[int, InFlight]]) -> None:
        assert self.sock is not None
        for _, flight in flights.values():
            if flight.job.cancelled and not flight.cancel_sent:
                flight.cancel_sent = True
                msg = {"cancel": flight.wid, "reason": flight.job.cancel_reason}
                self.sock.send(dumps(msg))

    def describe(self) -> dict[str, Any]:
        rss = rss_bytes(self.pid) if self.alive() and self.pid else None
        return {
            "index": self.index,
            "pid": self.pid,
            "alive": self.alive(),
            "ready": self.is_ready and self.alive(),
            "restarts": self.restarts,
            "recycled": self.recycled,
            "jobs": self.jobs,
            "rss_mb": round(rss / (1 << 20), 1) if rss else None,
            "memory_cap_mb": self.memory_cap // (1 << 20) if self.memory_cap else None,
        }


# ---- the worker side ----------------------------------------------------------------------


class WorkerContext:
    """What `job.context` is inside a worker: worker-local state and the device."""

    def __init__(self, device: str) -> None:
        self.device = device
        self.state: dict[str, Any] = {}
        # The daemon's limits (some ops bound their work by them), passed in $DHI_LIMITS.
        try:
            self.limits = Limits(**json.loads(os.environ.get("DHI_LIMITS", "{}")))
        except (TypeError, ValueError):
            self.limits = Limits()


def _die_with_parent() -> None:
    """Linux: the kernel kills this worker if its daemon dies (even by kill -9)."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def worker_main(endpoint: str, log_level: str = "info") -> int:
    from daemon import device, logs

    _die_with_parent()
    # The daemon may have died before PDEATHSIG was armed: then this worker is an orphan.
    parent = int(os.environ.get("DHI_SUPERVISOR_PID", os.getppid()))
    if os.getppid() != parent:
        return 0
    logs.setup(log_level)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the daemon decides when workers stop
    registry = ops.load_all()
    dev = device.current()
    warm = device.warm_up()
    ctx = zmq.Context()
    sock = ctx.socket(zmq.PAIR)
    sock.setsockopt(zmq.LINGER, 2000)
    sock.connect(endpoint)
    context = WorkerContext(dev)
    sock.send(dumps({"ready": {"pid": os.getpid(), "device": dev, "warmup_ms": warm}}))
    limits = Limits(max_pixels=1 << 40, max_message_bytes=1 << 40, max_buffers=64)
    running: dict[str, ops.Job] = {}
    exiting = False

    def drain_control() -> None:
        """Handle cancel/exit messages that arrived while a job runs."""
        nonlocal exiting
        while sock.poll(0):
            header = json.loads(sock.recv_multipart()[0])
            if "cancel" in header and header["cancel"] in running:
                running[header["cancel"]].cancel(str(header.get("reason", "cancelled")))
            elif header.get("exit"):
                exiting = True

    while not exiting:
        if not sock.poll(1000):
            if os.getppid() != parent:  # orphaned without PDEATHSIG (non-Linux)
                break
            continue
        frames = sock.recv_multipart(copy=False)
        header = json.loads(bytes(frames[0].buffer))
        if header.get("exit"):
            break
        if "run" not in header:
            continue
        jobs: list[ops.Job] = []
        pos = 1
        operation: ops.Operation | None = None
        for h in header["run"]:
            n = len(h.get("buffers", []))
            req = parse_request([dumps(h), *(f.buffer for f in frames[pos : pos + n])], limits)
            pos += n
            if req.op not in registry:  # its module failed to import here: see the log
                sock.send_multipart(
                    build_error(req.id, "internal", f"{req.op} is not loaded in the worker")
                )
                continue
            operation = registry[req.op]
            job = ops.Job(req.id, req.op, req.args, req.buffers, b"", None, context)

            def emit(fraction: float, stage: str, rid: str = req.id) -> None:
                sock.send(
                    dumps(
                        {
                            "dhi": 1,
                            "id": rid,
                            "event": "progress",
                            "fraction": min(1.0, max(0.0, float(fraction))),
                            "stage": stage,
                        }
                    )
                )
                drain_control()

            job._emit = emit
            running[req.id] = job
            jobs.append(job)
        if operation is None:
            continue
        for reply in execute(operation, jobs):
            sock.send_multipart(reply, copy=False)
        running.clear()
    sock.close(linger=500)
    ctx.term()
    return 0


if __name__ == "__main__":
    code = worker_main(sys.argv[1], *(sys.argv[2:3] or ["info"]))
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # skip interpreter teardown (torch's takes seconds); nothing is left to save
