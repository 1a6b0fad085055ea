"""The DHI daemon: a ZeroMQ ROUTER loop, a job table and a worker pool.

The socket loop only parses, routes and forwards; every operation that is not
marked `inline` runs on the worker pool, so a long job never blocks the loop.
Workers hand their replies back through a queue and wake the loop with an empty
message on an inproc PUSH/PULL pair, because a ZeroMQ socket must only be used from
the thread that owns it. Image data is never copied on the way: requests are parsed
from zero-copy frames, and results are sent from the arrays' own memory.
"""

from __future__ import annotations

import logging
import os
import queue
import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import zmq
from zmq.utils.monitor import recv_monitor_message

from daemon import __version__, ops
from daemon.protocol import (
    PROTOCOL,
    Limits,
    ProtocolError,
    build_error,
    build_progress,
    build_result,
    parse_request,
    peek_id,
)

log = logging.getLogger("dhi.server")

DEFAULT_ENDPOINT = "tcp://127.0.0.1:5555"
REPLY_ENDPOINT = "inproc://dhi-replies"


def default_endpoint() -> str:
    return os.environ.get("DHI_ENDPOINT", DEFAULT_ENDPOINT)


@dataclass
class JobEntry:
    job: ops.Job
    started: float


class Server:
    def __init__(
        self,
        endpoint: str | None = None,
        workers: int = 2,
        limits: Limits | None = None,
        context: zmq.Context | None = None,
    ) -> None:
        self.endpoint = endpoint or default_endpoint()
        self.workers = max(1, workers)
        self.limits = limits or Limits()
        self.ctx = context or zmq.Context.instance()
        self.started_at = time.time()
        self.operations = ops.load_all()
        self._jobs: dict[tuple[bytes, str], JobEntry] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._local = threading.local()
        self._outbox: queue.SimpleQueue[list[Any]] = queue.SimpleQueue()
        self._pool = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="dhi-worker")
        self.router: zmq.Socket | None = None
        self.bound_endpoint: str | None = None
        self._peers: dict[int, bytes] = {}  # connection fd -> client identity
        self.state: dict[str, Any] = {}  # shared, daemon-wide state for feature modules

    # ---- lifecycle ----------------------------------------------------------------------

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
        router.bind(self.endpoint)
        self.router = router
        self.bound_endpoint = router.getsockopt(zmq.LAST_ENDPOINT).decode()
        # ROUTER_NOTIFY is a draft API missing from pyzmq's wheels, so disconnects are found
        # through the socket monitor: its events carry the connection's file descriptor, and
        # each request's frames carry the same descriptor (SRCFD) for its client identity.
        self.monitor = router.get_monitor_socket(zmq.EVENT_DISCONNECTED)
        self.replies = self.ctx.socket(zmq.PULL)
        self.replies.bind(REPLY_ENDPOINT + f"-{id(self)}")
        log.info("listening", extra={"endpoint": self.bound_endpoint, "workers": self.workers})
        return self.bound_endpoint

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
                if self.router in events:
                    self._drain_requests()
                if self.monitor in events:
                    self._drain_monitor()
        finally:
            self._shutdown()

    def _shutdown(self) -> None:
        log.info("shutting down", extra={"jobs": len(self._jobs)})
        with self._lock:
            for entry in self._jobs.values():
                entry.job.cancel("the daemon is shutting down")
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._drain_replies()
        if self.router is not None:
            self.router.disable_monitor()
            self.monitor.close(linger=0)
            self.router.close(linger=0)
        self.replies.close(linger=0)
        log.info("stopped")

    # ---- the socket loop ----------------------------------------------------------------

    def _drain_replies(self) -> None:
        assert self.router is not None
        while True:  # empty the wake-up messages, then the outbox
            try:
                self.replies.recv(zmq.NOBLOCK)
            except zmq.Again:
                break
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
            if len(raw) > 1:
                self._track_peer(identity, raw[1])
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

    def _track_peer(self, identity: bytes, frame: zmq.Frame) -> None:
        try:
            fd = frame.get(zmq.SRCFD)
        except zmq.ZMQError:
            return
        if self._peers.get(fd) != identity:
            self._peers[fd] = identity

    def _drain_monitor(self) -> None:
        while True:
            try:
                event = recv_monitor_message(self.monitor, zmq.NOBLOCK)
            except zmq.Again:
                return
            if event["event"] == zmq.EVENT_DISCONNECTED:
                identity = self._peers.pop(int(event["value"]), None)
                if identity is not None:
                    self._client_gone(identity)

    def _send(self, identity: bytes, frames: list[bytes]) -> None:
        assert self.router is not None
        try:
            self.router.send_multipart([identity, *frames], copy=False)
        except zmq.ZMQError as exc:
            log.debug("reply dropped: %s", exc)

    def _handle(self, identity: bytes, body: list[Any]) -> None:
        try:
            req = parse_request(body, self.limits)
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
        job = ops.Job(req.id, req.op, req.args, req.buffers, client=identity, context=self)
        if operation.inline:
            self._send(identity, self._run(operation, job))
            return
        key = (identity, req.id)
        with self._lock:
            mine = sum(1 for (c, _) in self._jobs if c == identity)
            if key in self._jobs:
                busy = f'a job with id "{req.id}" is already running for this client; use a new id'
                self._send(identity, build_error(req.id, "bad_request", busy))
                return
            if mine >= self.limits.max_jobs_per_client:
                self._send(
                    identity,
                    build_error(
                        req.id,
                        "busy",
                        f"{mine} jobs already in flight for this client (limit "
                        f"{self.limits.max_jobs_per_client}); retry after one finishes",
                    ),
                )
                return
            if len(self._jobs) >= self.limits.max_jobs_total:
                self._send(
                    identity,
                    build_error(
                        req.id,
                        "busy",
                        f"the daemon is running {len(self._jobs)} jobs (limit "
                        f"{self.limits.max_jobs_total}); retry in a few seconds",
                    ),
                )
                return
            self._jobs[key] = JobEntry(job, time.monotonic())
        job._emit = lambda fraction, stage: self._push(
            identity, build_progress(job.id, fraction, stage)
        )
        log.info("job started", extra={"id": req.id, "op": req.op})
        self._pool.submit(self._work, operation, job, key)

    # ---- workers ------------------------------------------------------------------------

    def _push(self, identity: bytes, frames: list[Any]) -> None:
        self._outbox.put([identity, *frames])
        sock = getattr(self._local, "push", None)
        if sock is None:
            sock = self.ctx.socket(zmq.PUSH)
            sock.setsockopt(zmq.LINGER, 1000)
            sock.connect(REPLY_ENDPOINT + f"-{id(self)}")
            self._local.push = sock
        sock.send(b"")

    def _run(self, operation: ops.Operation, job: ops.Job) -> list[bytes]:
        try:
            job.check_cancelled()
            out = operation.handler(job)
            return build_result(job.id, out.result, out.buffers)
        except ProtocolError as err:
            return build_error(job.id, err.code, err.message)
        except MemoryError:
            return build_error(
                job.id, "too_large", "the job ran out of memory; send a smaller image"
            )
        except Exception as exc:  # noqa: BLE001
            log.exception("job failed", extra={"id": job.id, "op": job.op})
            return build_error(job.id, "internal", f"{job.op} failed: {type(exc).__name__}: {exc}")

    def _work(self, operation: ops.Operation, job: ops.Job, key: tuple[bytes, str]) -> None:
        t0 = time.monotonic()
        try:
            reply = self._run(operation, job)
        finally:
            with self._lock:
                self._jobs.pop(key, None)
        log.info(
            "job finished",
            extra={"id": job.id, "op": job.op, "ms": round(1000 * (time.monotonic() - t0), 1)},
        )
        self._push(job.client, reply)

    # ---- job table ----------------------------------------------------------------------

    def _client_gone(self, identity: bytes) -> None:
        with self._lock:
            mine = [e.job for (c, _), e in self._jobs.items() if c == identity]
        for job in mine:
            job.cancel("the client disconnected")
        if mine:
            log.info("client gone, jobs cancelled", extra={"jobs": [j.id for j in mine]})

    def cancel(self, identity: bytes, target: str) -> bool:
        """Cancel `target`: the caller's own job of that id, else the only job anywhere with it."""
        with self._lock:
            entry = self._jobs.get((identity, target))
            if entry is None:
                matches = [e for (_, rid), e in self._jobs.items() if rid == target]
                entry = matches[0] if len(matches) == 1 else None
        if entry is None:
            return False
        entry.job.cancel("cancelled by request")
        return True

    def jobs(self) -> list[dict[str, Any]]:
        now = time.monotonic()
        with self._lock:
            return [
                {"id": rid, "op": e.job.op, "seconds": round(now - e.started, 3)}
                for (_, rid), e in self._jobs.items()
            ]

    def describe(self) -> dict[str, Any]:
        from daemon import weights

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
            "jobs_in_flight": len(self._jobs),
        }


def run_server(endpoint: str | None, workers: int, limits: Limits) -> int:
    server = Server(endpoint, workers, limits)
    try:
        server.bind()
    except zmq.ZMQError as exc:
        log.error("cannot bind", extra={"endpoint": server.endpoint, "why": str(exc)})
        print(
            f"dhi serve: cannot bind {server.endpoint}: {exc}. Is another daemon running? "
            "Pick another address with --bind.",
            flush=True,
        )
        return 2

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("signal", extra={"signal": signal.Signals(signum).name})
        server.stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    # A line on stdout that scripts and tests can wait for.
    print(f"DHI daemon {__version__} listening on {server.bound_endpoint}", flush=True)
    server.serve_forever()
    return 0
