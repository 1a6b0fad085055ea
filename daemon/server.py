"""The DHI daemon: a ZeroMQ ROUTER loop, a job table, fair queues and execution lanes.

The socket loop only parses, admits, routes and forwards; it never runs a job, except the
few `inline` ones (ping, info, cancel, stats). Every other job is admitted by the scheduler
(bounded per client and in total, else `busy` with a retry-after hint) into a round-robin
queue, and taken from there by an execution lane:

- thread lanes (`--workers N`) run ops in this process, where `job.context` is the Server;
- process lanes (`--procs M`) each own one supervised worker process (daemon/workers.py)
  and run the ops registered with `isolate=True` (model inference), batched when the op
  has a batch hook.

Lanes hand their replies back through a queue and wake the loop with an empty message on an
inproc PUSH/PULL pair, because a ZeroMQ socket must only be used from the thread that owns
it. Image data is never copied on the way: requests are parsed from zero-copy frames, and
results are sent from the arrays' own memory (or forwarded frame by frame from a worker).

Security (daemon/security.py): loopback and ipc binds are open; any other bind needs CURVE
keys and an authorised-clients folder, checked by a ZAP handler that logs every rejection.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zmq
from zmq.utils.monitor import recv_monitor_message

from daemon import __version__, device, ops
from daemon.metrics import Metrics
from daemon.peers import PeerTable
from daemon.protocol import (
    PROTOCOL,
    Limits,
    ProtocolError,
    Request,
    build_error,
    build_progress,
    compress_reply,
    dumps,
    parse_request,
    peek_id,
    pick_codec,
)
from daemon.scheduler import Busy, FairQueue, Scheduler, Task, default_batch_key
from daemon.workers import WorkerFailed, WorkerProcess, execute, run_one

log = logging.getLogger("dhi.server")

DEFAULT_ENDPOINT = "tcp://127.0.0.1:5555"
REPLY_ENDPOINT = "inproc://dhi-replies"
MAX_DECODING = 4  # compressed uploads being decoded at once (each up to max_message_bytes)
MAX_DECODING_PER_CLIENT = 2


def default_endpoint() -> str:
    return os.environ.get("DHI_ENDPOINT", DEFAULT_ENDPOINT)


@dataclass
class StudioOptions:
    """Studio-mode settings of `dhi serve` (defaults suit one artist on a laptop)."""

    device: str = "cpu"  # already resolved by daemon.device.resolve
    curve_dir: Path | None = None  # given explicitly: CURVE even on loopback
    procs: int | None = None  # worker processes; None: 1 if any op is isolated, else 0
    max_batch: int = 8
    max_wait_ms: float = 5.0
    worker_memory_mb: int = 4096
    log_level: str = "info"


@dataclass
class Upload:
    """A compressed request being decoded off the loop, before admission."""

    owner: str  # the fairness key (daemon.scheduler): one client may not take every slot
    cancelled: threading.Event


def busy_error(rid: str | None, message: str, retry_after: float) -> list[bytes]:
    """A v1 `busy` error with the optional `retry_after` hint (seconds), see PROTOCOL.md."""
    error = {"code": "busy", "message": message, "retry_after": retry_after}
    return [dumps({"dhi": PROTOCOL, "id": rid, "event": "error", "error": error})]


class Server:
    def __init__(
        self,
        endpoint: str | None = None,
        workers: int = 2,
        limits: Limits | None = None,
        context: zmq.Context | None = None,
        options: StudioOptions | None = None,
    ) -> None:
        self.endpoint = endpoint or default_endpoint()
        self.workers = max(1, workers)
        self.limits = limits or Limits()
        self.options = options or StudioOptions()
        self.ctx = context or zmq.Context.instance()
        self.started_at = time.time()
        # Keys first: a daemon that must refuse to start says so before loading any model.
        self._keys = self._load_keys()
        self.operations = ops.load_all()
        self._jobs: dict[tuple[bytes, str], Task] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._closing = threading.Event()
        self._local = threading.local()
        self._outbox: queue.SimpleQueue[list[Any]] = queue.SimpleQueue()
        # Compressed uploads are decoded on a helper thread, then admitted on the loop: the
        # loop runs `_soon`'s callables when woken. `_decoding` holds their cancel flags.
        self._soon: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._decoder = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dhi-decode")
        self._decoding: dict[tuple[bytes, str], Upload] = {}
        self.router: zmq.Socket | None = None
        self.bound_endpoint: str | None = None
        self._peers = PeerTable()  # connection fd -> client identity
        self._owners: dict[bytes, str] = {}  # client identity -> fairness key
        self.state: dict[str, Any] = {}  # shared, daemon-wide state for feature modules
        self.metrics = Metrics()
        self.authenticator: Any = None
        isolated = any(o.isolate for o in self.operations.values())
        procs = self.options.procs
        self.procs = max(0, procs if procs is not None else (1 if isolated else 0))
        self.scheduler = Scheduler(
            self.limits.max_jobs_per_client, self.limits.max_jobs_total, self.workers + self.procs
        )
        wait = self.options.max_wait_ms / 1000.0
        self.max_batch = max(1, self.options.max_batch)
        self._threadq = FairQueue("threads", self.max_batch, wait)
        self._procq = FairQueue("processes", self.max_batch, wait)
        self._worker_dir: Path | None = None
        self._workers: list[WorkerProcess] = []
        self._lanes: list[threading.Thread] = []

    # ---- lifecycle ----------------------------------------------------------------------

    def _load_keys(self) -> Any:
        """CURVE keys for non-loopback binds (required) or when a key folder was given;
        None for an open loopback/ipc daemon. Raises CurveRequired or KeyFileError."""
        from daemon import security

        curve_dir = self.options.curve_dir
        if curve_dir is None and security.is_loopback(self.endpoint):
            return None
        return security.server_keys(curve_dir or security.default_curve_dir(), self.endpoint)

    def _secure(self, router: zmq.Socket) -> None:
        from daemon import security

        keys = self._keys
        if keys is None:
            return
        auth = security.StudioAuthenticator(self.ctx, keys.authorised)
        auth.start_curve()
        self.authenticator = auth
        security.secure_server_socket(router, keys)
        n = len(security.authorised_keys(keys.authorised))
        log.info("CURVE on", extra={"authorised": str(keys.authorised), "clients": n})
        if n == 0:
            log.warning(
                "no client is authorised yet: every connection will be refused; add one "
                "with `dhi keys authorise CLIENT.key`",
                extra={"folder": str(keys.authorised)},
            )

    def bind(self) -> str:
        router = self.ctx.socket(zmq.ROUTER)
        router.setsockopt(zmq.LINGER, 0)
        # libzmq drops a peer that sends a frame larger than this, before buffering it.
        router.setsockopt(zmq.MAXMSGSIZE, self.limits.max_message_bytes + (1 << 20))
        router.setsockopt(zmq.SNDHWM, 10000)
        router.setsockopt(zmq.RCVHWM, 10000)
        # Heartbeats find peers that vanished without closing TCP (a pulled cable).
        router.setsockopt(zmq.HEARTBEAT_IVL, 2000)
        router.setsockopt(zmq.HEARTBEAT_TIMEOUT, 6000)
        try:
            self._secure(router)
            router.bind(self.endpoint)
        except BaseException:
            router.close(linger=0)
            if self.authenticator is not None:
                self.authenticator.stop()
            raise
        self.router = router
        self.bound_endpoint = router.getsockopt(zmq.LAST_ENDPOINT).decode()
        # Disconnects are found through the socket monitor, whose events carry the
        # connection's file descriptor; each request's frames carry the same descriptor
        # (SRCFD) for its client identity (daemon/peers.py).
        self.monitor = router.get_monitor_socket(zmq.EVENT_ACCEPTED | zmq.EVENT_DISCONNECTED)
        self.replies = self.ctx.socket(zmq.PULL)
        self.replies.bind(REPLY_ENDPOINT + f"-{id(self)}")
        self._start_lanes()
        log.info(
            "listening",
            extra={
                "endpoint": self.bound_endpoint,
                "workers": self.workers,
                "procs": self.procs,
                "device": device.current(),
                "curve": self.authenticator is not None,
                "max_batch": self.max_batch,
            },
        )
        return self.bound_endpoint

    def _start_lanes(self) -> None:
        for i in range(self.workers):
            t = threading.Thread(target=self._thread_lane, name=f"dhi-worker-{i}", daemon=True)
            t.start()
            self._lanes.append(t)
        if self.procs:
            self._worker_dir = Path(tempfile.mkdtemp(prefix="dhi-workers-"))
        gpus = device.cuda_count() if device.current() == "cuda" else 0
        for i in range(self.procs):
            w = WorkerProcess(
                i,
                self.ctx,
                f"cuda:{i % gpus}" if gpus > 1 else device.current(),  # spread over GPUs
                self.options.worker_memory_mb,
                self.options.log_level,
                self._worker_dir,
                self.limits,
            )
            self._workers.append(w)
            t = threading.Thread(target=self._proc_lane, args=(w,), name=f"dhi-proc-{i}")
            t.daemon = True
            t.start()
            self._lanes.append(t)

    def stop(self) -> None:
        self._stop.set()

    def serve_forever(self) -> None:
        if self.router is None:
            self.bind()
        assert self.router is not None
        poller = zmq.Poller()
        poller.register(self.router, zmq.POLLIN)
        poller.register(self.replies, zmq.POLLIN)
        poller.register(self.monitor, zmq.POLLIN)
        try:
            while not self._stop.is_set():
                events = dict(poller.poll(100))
                if self.replies in events:
                    self._drain_replies()
                if self.monitor in events:
                    self._drain_monitor()
                if self.router in events:
                    self._drain_requests()
        finally:
            self._shutdown()

    def _shutdown(self) -> None:
        log.info("shutting down", extra={"jobs": len(self._jobs)})
        self._closing.set()
        self._decoder.shutdown(wait=True, cancel_futures=True)
        for identity, rid in list(self._decoding):
            self._send(identity, build_error(rid, "cancelled", "the daemon is shutting down"))
        self._decoding.clear()
        for task in self._threadq.close() + self._procq.close():
            self._finish(task, build_error(task.job.id, "cancelled", "the daemon is shutting down"))
        with self._lock:
            for task in self._jobs.values():
                task.job.cancel("the daemon is shutting down")
        for t in self._lanes:
            t.join(10)
        self._drain_replies()
        if self.router is not None:
            self.router.disable_monitor()
            self.monitor.close(linger=0)
            self.router.close(linger=0)
        self.replies.close(linger=0)
        if self.authenticator is not None:
            self.authenticator.stop()
        if self._worker_dir is not None:
            shutil.rmtree(self._worker_dir, ignore_errors=True)
        log.info("stopped")

    # ---- the socket loop ----------------------------------------------------------------

    def _drain_replies(self) -> None:
        assert self.router is not None
        while True:  # empty the wake-up messages, then run what was handed back, then the outbox
            try:
                self.replies.recv(zmq.NOBLOCK)
            except zmq.Again:
                break
        while True:
            try:
                callback = self._soon.get_nowait()
            except queue.Empty:
                break
            callback()
        while True:
            try:
                frames = self._outbox.get_nowait()
            except queue.Empty:
                return
            try:
                self.router.send_multipart(frames, copy=False)
            except zmq.ZMQError as exc:  # the client is gone: its reply has nowhere to go
                log.debug("reply dropped: %s", exc)

    def _drain_requests(self) -> None:
        assert self.router is not None
        for _ in range(1000):  # bounded, so replies are not starved by a flood
            try:
                raw = self.router.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            identity, body = raw[0].bytes, [f.buffer for f in raw[1:]]
            # Every event that precedes this request is readable now (daemon/peers.py).
            self._drain_monitor()
            if len(raw) > 1 and not self._track_peer(identity, raw[1]):
                rid = peek_id(bytes(body[0]))
                log.info("client gone, request dropped", extra={"jobs": [rid]})
                continue
            try:
                self._handle(identity, body)
            except Exception:  # noqa: BLE001 - the loop must survive anything
                log.exception("unexpected error handling a message")
                self._send(
                    identity,
                    build_error(
                        peek_id(bytes(body[0])) if body else None,
                        "internal",
                        "unexpected server error; see the daemon log",
                    ),
                )

    def _track_peer(self, identity: bytes, frame: zmq.Frame) -> bool:
        """Note who sent this request; False if the sender has already gone."""
        try:
            fd = frame.get(zmq.SRCFD)
        except zmq.ZMQError:
            return True
        gone = self._peers.seen(fd, identity)
        for other in gone:
            if other != identity:
                self._forget(other)
        if identity in gone:
            return False
        if identity not in self._owners:
            # With CURVE, fairness and per-client limits follow the artist's key, so that
            # opening more connections does not buy a bigger share.
            owner = identity.hex()
            if self.authenticator is not None:
                with contextlib.suppress(zmq.ZMQError):
                    owner = "key:" + frame.get("User-Id")
            self._owners[identity] = owner
        return True

    def _drain_monitor(self) -> None:
        while True:
            try:
                event = recv_monitor_message(self.monitor, zmq.NOBLOCK)
            except zmq.Again:
                return
            fd = int(event["value"])
            if event["event"] == zmq.EVENT_ACCEPTED:
                identity = self._peers.accepted(fd)
            elif event["event"] == zmq.EVENT_DISCONNECTED:
                identity = self._peers.disconnected(fd)
            else:
                continue
            if identity is not None:
                self._forget(identity)

    def _forget(self, identity: bytes) -> None:
        uploads = [k for k in self._decoding if k[0] == identity]
        for key in uploads:
            self._decoding.pop(key).cancelled.set()  # nobody would hear its answer
        if uploads:
            log.info("client gone, uploads dropped", extra={"jobs": [rid for _, rid in uploads]})
        self._client_gone(identity)
        self._owners.pop(identity, None)

    def _send(self, identity: bytes, frames: list[Any]) -> None:
        assert self.router is not None
        try:
            self.router.send_multipart([identity, *frames], copy=False)
        except zmq.ZMQError as exc:
            log.debug("reply dropped: %s", exc)

    def _handle(self, identity: bytes, body: list[Any]) -> None:
        try:
            req = parse_request(body, self.limits, decode=False)
        except ProtocolError as err:
            rid = err.request_id
            if rid is None and body:
                rid = peek_id(bytes(body[0]))
            log.info("rejected", extra={"id": rid, "code": err.code, "why": err.message})
            self._send(identity, build_error(rid, err.code, err.message))
            return
        operation = self.operations.get(req.op)
        if operation is None:
            known = ", ".join(sorted(self.operations))
            self._send(
                identity,
                build_error(req.id, "unknown_op", f'unknown operation "{req.op}"; known: {known}'),
            )
            return
        if req.encoded and not operation.inline:
            self._decode_later(identity, req, operation)
            return
        try:
            req.decode()  # inline ops are small; they are answered at once
        except ProtocolError as err:
            self._send(identity, build_error(req.id, err.code, err.message))
            return
        self._admit(identity, req, operation)

    def _duplicate(self, identity: bytes, rid: str) -> bool:
        """True (and answered) when this client already has a job of that id in flight."""
        key = (identity, rid)
        if key not in self._jobs and key not in self._decoding:
            return False
        busy = f'a job with id "{rid}" is already running for this client; use a new id'
        self._send(identity, build_error(rid, "bad_request", busy))
        return True

    def _decode_later(self, identity: bytes, req: Request, operation: ops.Operation) -> None:
        """Decompress a request's buffers on the decode thread, then admit it on the loop."""
        if self._duplicate(identity, req.id):
            return
        owner = self._owners.get(identity, identity.hex())
        mine = sum(1 for u in self._decoding.values() if u.owner == owner)
        if len(self._decoding) >= MAX_DECODING or mine >= MAX_DECODING_PER_CLIENT:
            self.metrics.busy("decoding")
            why = (
                f"{mine} of this client's compressed uploads are being decoded (limit "
                f"{MAX_DECODING_PER_CLIENT})"
                if mine >= MAX_DECODING_PER_CLIENT
                else f"{MAX_DECODING} compressed uploads are being decoded"
            )
            self._send(identity, busy_error(req.id, why + "; send again shortly", 0.5))
            return
        cancelled = threading.Event()
        self._decoding[(identity, req.id)] = Upload(owner, cancelled)
        self._send(identity, build_progress(req.id, 0.0, "decoding"))  # the artist sees it

        def work() -> None:
            error: ProtocolError | None = None
            try:
                if not cancelled.is_set():
                    req.decode()
            except ProtocolError as exc:
                error = exc
            except Exception:  # noqa: BLE001 - a bug here must still answer the client
                log.exception("decoding failed", extra={"id": req.id})
                error = ProtocolError("internal", "decoding the buffers failed", req.id)
            self._call_soon(lambda: self._decoded(identity, req, operation, error))

        self._decoder.submit(work)

    def _decoded(
        self,
        identity: bytes,
        req: Request,
        operation: ops.Operation,
        error: ProtocolError | None,
    ) -> None:
        upload = self._decoding.pop((identity, req.id), None)
        if upload is None:  # its client has gone meanwhile
            return
        if upload.cancelled.is_set():
            self._send(identity, build_error(req.id, "cancelled", "cancelled by request"))
        elif error is not None:
            log.info("rejected", extra={"id": req.id, "code": error.code, "why": error.message})
            self._send(identity, build_error(req.id, error.code, error.message))
        else:
            self._admit(identity, req, operation)

    def _call_soon(self, callback: Callable[[], None]) -> None:
        """Run `callback` on the socket loop (from any thread)."""
        self._soon.put(callback)
        self._wake()

    def _admit(self, identity: bytes, req: Request, operation: ops.Operation) -> None:
        job = ops.Job(req.id, req.op, req.args, req.buffers, client=identity, context=self)
        codec = pick_codec(req.accept)
        if operation.inline:
            self._send(identity, compress_reply(run_one(operation, job), codec))
            return
        key = (identity, req.id)
        if self._duplicate(identity, req.id):
            return
        batch_key = None
        if operation.batch is not None and self.max_batch > 1:
            try:
                batch_key = (operation.batch_key or default_batch_key)(job)
            except ProtocolError as err:  # the op's own argument checks, answered at once
                self._send(identity, build_error(req.id, err.code, err.message))
                return
            except Exception:  # noqa: BLE001 - an unkeyable job simply runs alone
                log.exception("batch key failed", extra={"id": req.id, "op": req.op})
        owner = self._owners.get(identity, identity.hex())
        task = Task(job, operation, identity, owner, batch_key, codec=codec)
        try:
            self.scheduler.admit(task)
        except Busy as busy:
            self.metrics.busy(busy.scope)
            self._send(identity, busy_error(req.id, busy.message, busy.retry_after))
            return
        with self._lock:
            self._jobs[key] = task
        job._emit = lambda fraction, stage: self._push(
            identity, build_progress(job.id, fraction, stage)
        )
        lane = self._procq if operation.isolate and self.procs else self._threadq
        log.info("job queued", extra={"id": req.id, "op": req.op, "client": owner[:16]})
        lane.put(task)

    # ---- execution lanes ----------------------------------------------------------------

    def _push(self, identity: bytes, frames: list[Any]) -> None:
        self._outbox.put([identity, *frames])
        self._wake()

    def _wake(self) -> None:
        """Wake the socket loop (it owns the ROUTER, so only it may send)."""
        sock = getattr(self._local, "push", None)
        if sock is None:
            sock = self.ctx.socket(zmq.PUSH)
            sock.setsockopt(zmq.LINGER, 1000)
            sock.connect(REPLY_ENDPOINT + f"-{id(self)}")
            self._local.push = sock
        sock.send(b"")

    def _begin(self, tasks: list[Task]) -> None:
        now = time.monotonic()
        for t in tasks:
            t.started = now
        first = tasks[0]
        if first.batch_key is not None:
            self.metrics.batch(first.operation.name, len(tasks))
        log.info(
            "job started",
            extra={
                "id": [t.job.id for t in tasks] if len(tasks) > 1 else first.job.id,
                "op": first.job.op,
                "batch": len(tasks),
            },
        )

    def _finish(self, task: Task, frames: list[Any]) -> None:
        """Send a task's final reply and forget it (exactly once per admitted task)."""
        with self._lock:
            if self._jobs.get(task.key) is task:
                del self._jobs[task.key]
        now = time.monotonic()
        started = task.started or now
        try:
            code = _outcome(frames)
        except Exception:  # noqa: BLE001
            code = "internal"
        self.metrics.job_done(task.job.op, code, now - task.submitted, started - task.submitted)
        self.scheduler.done(task, (now - started) if task.started else None)
        log.info(
            "job finished",
            extra={
                "id": task.job.id,
                "op": task.job.op,
                "outcome": code,
                "ms": round(1000 * (now - started), 1),
                "queued_ms": round(1000 * (started - task.submitted), 1),
            },
        )
        # On the lane's thread, not the socket loop: compressing takes milliseconds.
        self._push(task.identity, compress_reply(frames, task.codec))

    def _thread_lane(self) -> None:
        while not self._closing.is_set():
            tasks = self._threadq.take()
            if not tasks:
                continue
            try:
                self._begin(tasks)
                replies = execute(tasks[0].operation, [t.job for t in tasks])
            except Exception as exc:  # noqa: BLE001 - a lane must outlive any bug
                log.exception("lane failed", extra={"op": tasks[0].job.op})
                replies = [
                    build_error(t.job.id, "internal", f"{t.job.op} failed: {exc!r}") for t in tasks
                ]
            for task, frames in zip(tasks, replies, strict=True):
                self._finish(task, frames)

    def _proc_lane(self, worker: WorkerProcess) -> None:
        try:
            # Start with the daemon: models load and warm up before the first artist's request.
            started = self._ensure_worker(worker, first=True)
            while not self._closing.is_set():
                tasks = self._procq.take()
                if not tasks:
                    continue
                if not started:  # the first start failed: try again for this job
                    started = self._ensure_worker(worker, first=True)
                if not self._ensure_worker(worker):
                    for t in tasks:
                        self._finish(
                            t,
                            build_error(
                                t.job.id,
                                "internal",
                                f"the worker process for {t.job.op} cannot start; "
                                "see the daemon log for the reason",
                            ),
                        )
                    continue
                self._begin(tasks)
                done: set[int] = set()

                def on_reply(i: int, frames: list[Any], final: bool, tasks=tasks, done=done):
                    if final:
                        done.add(i)
                        self._finish(tasks[i], frames)
                    else:
                        self._push(tasks[i].identity, frames)

                try:
                    worker.run([t.job for t in tasks], on_reply)
                except Exception as exc:  # noqa: BLE001 - a dead worker, or a bug here
                    if not isinstance(exc, WorkerFailed):
                        log.exception("worker lane failed", extra={"worker": worker.index})
                    for i, t in enumerate(tasks):  # never silence: every job gets an answer
                        if i not in done:
                            self._finish(t, build_error(t.job.id, "internal", str(exc)))
                    self._ensure_worker(worker, why=str(exc) or type(exc).__name__)
                else:
                    try:
                        worker.recycle_if_over_cap(self._closing.is_set)
                    except WorkerFailed as exc:  # the next job's _ensure_worker tries again
                        log.error("worker recycling failed", extra={"why": str(exc)})
        finally:
            worker.stop()

    def _ensure_worker(self, worker: WorkerProcess, first: bool = False, why: str = "") -> bool:
        """Start (or restart) a lane's worker; False if it cannot be started now."""
        if worker.alive() and not why:
            return True
        try:
            if first:
                worker.start(self._closing.is_set)
            else:
                worker.restart(why or "the worker was not running", self._closing.is_set)
            return True
        except WorkerFailed as exc:
            if self._closing.is_set():
                return False  # stopped on purpose: the daemon is shutting down
            log.error("worker failed to start", extra={"worker": worker.index, "why": str(exc)})
            time.sleep(1.0)  # no tight restart loop on a worker that cannot start
            return False

    # ---- job table ----------------------------------------------------------------------

    def _dequeue(self, pred: Any) -> list[Task]:
        return self._threadq.remove(pred) + self._procq.remove(pred)

    def _client_gone(self, identity: bytes) -> None:
        with self._lock:
            mine = [t for (c, _), t in self._jobs.items() if c == identity]
        for task in mine:
            task.job.cancel("the client disconnected")
        for task in self._dequeue(lambda t: t.identity == identity):
            self._finish(task, build_error(task.job.id, "cancelled", "the client disconnected"))
        if mine:
            log.info("client gone, jobs cancelled", extra={"jobs": [t.job.id for t in mine]})

    def cancel(self, identity: bytes, target: str) -> bool:
        """Cancel `target`: the caller's own job of that id, else the only job anywhere with it."""
        with self._lock:
            task = self._jobs.get((identity, target))
            if task is None:
                matches = [t for (_, rid), t in self._jobs.items() if rid == target]
                task = matches[0] if len(matches) == 1 else None
        if task is None:
            return self._cancel_decoding(identity, target)
        task.job.cancel("cancelled by request")
        for queued in self._dequeue(lambda t: t is task):  # never started: answer it now
            self._finish(queued, build_error(queued.job.id, "cancelled", "cancelled by request"))
        return True

    def _cancel_decoding(self, identity: bytes, target: str) -> bool:
        """Cancel an upload still being decoded; it is answered `cancelled` when decoded."""
        upload = self._decoding.get((identity, target))
        if upload is None:
            matches = [u for (_, rid), u in self._decoding.items() if rid == target]
            upload = matches[0] if len(matches) == 1 else None
        if upload is None:
            return False
        upload.cancelled.set()
        return True

    def describe(self) -> dict[str, Any]:
        from daemon import onnx_cache, weights

        return {
            "version": __version__,
            "protocol": PROTOCOL,
            "endpoint": self.bound_endpoint,
            "workers": self.workers,
            "operations": [
                {"name": o.name, "summary": o.summary}
                for o in sorted(self.operations.values(), key=lambda o: o.name)
            ],
            "models": [m.as_json() for m in weights.statuses()],
            "limits": self.limits.as_dict(),
            "jobs_in_flight": len(self._jobs) + len(self._decoding),
            "device": device.current(),
            "backends": onnx_cache.describe_backends(),
            "curve": self.authenticator is not None,
        }

    def stats(self) -> dict[str, Any]:
        """Health and metrics for the `stats` op and `dhi stats`."""
        with self._lock:
            running = sum(1 for t in self._jobs.values() if t.started is not None)
            in_flight = len(self._jobs)
        decoding = len(self._decoding)
        workers = [w.describe() for w in self._workers]
        out: dict[str, Any] = {
            "version": __version__,
            "endpoint": self.bound_endpoint,
            "uptime_s": round(time.time() - self.started_at, 1),
            "device": device.describe(),
            "security": {
                "curve": self.authenticator is not None,
                "rejected_handshakes": getattr(self.authenticator, "rejected", 0),
            },
            "queues": {
                q.name: {"depth": q.depth(), "by_client": _top(q.depths())}
                for q in (self._threadq, self._procq)
            },
            "jobs_in_flight": in_flight + decoding,
            "running": running,
            "decoding": decoding,
            "admission": self.scheduler.totals(),
            "limits": {
                "max_jobs_per_client": self.limits.max_jobs_per_client,
                "max_jobs_total": self.limits.max_jobs_total,
            },
            "batching": {"max_batch": self.max_batch, "max_wait_ms": self.options.max_wait_ms},
            "lanes": {"threads": self.workers, "processes": self.procs},
            "workers": workers,
            "worker_restarts": sum(w["restarts"] for w in workers),
            "worker_recycles": sum(w["recycled"] for w in workers),
        }
        out.update(self.metrics.snapshot())
        return out


def _top(depths: dict[str, int], n: int = 10) -> dict[str, int]:
    top = sorted(depths.items(), key=lambda kv: -kv[1])[:n]
    return {owner[:16]: d for owner, d in top}


def _outcome(frames: list[Any]) -> str:
    import json

    header = json.loads(bytes(frames[0]))
    if header.get("event") == "error":
        return str((header.get("error") or {}).get("code", "internal"))
    return "ok"


def run_server(
    endpoint: str | None, workers: int, limits: Limits, options: StudioOptions | None = None
) -> int:
    from daemon.security import CurveRequired, KeyFileError

    options = options or StudioOptions()
    device.set_current(options.device)
    try:
        server = Server(endpoint, workers, limits, options=options)
        server.bind()
    except (CurveRequired, KeyFileError) as exc:
        log.error("cannot start", extra={"why": str(exc)})
        print(f"dhi serve: {exc}", file=sys.stderr, flush=True)
        return 2
    except zmq.ZMQError as exc:
        endpoint = endpoint or default_endpoint()
        log.error("cannot bind", extra={"endpoint": endpoint, "why": str(exc)})
        print(
            f"dhi serve: cannot bind {endpoint}: {exc}. Is another daemon running? "
            "Pick another address with --bind.",
            flush=True,
        )
        return 2
    if server.procs == 0:
        device.warm_up()  # no worker processes: models run (and warm up) in this process

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal", extra={"signal": signal.Signals(signum).name})
        server.stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    # A line on stdout that scripts and tests can wait for.
    print(f"DHI daemon {__version__} listening on {server.bound_endpoint}", flush=True)
    server.serve_forever()
    return 0
