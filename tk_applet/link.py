"""The applet's link to the daemon: a job thread and a heartbeat thread, never the Tk loop.

A ZeroMQ socket belongs to the thread that made it, so each thread owns its own `Client`.
Both report to the UI only through `events`, a `queue.Queue` the Tk loop drains with
`after()`. The heartbeat calls `settings_get` (an inline op, answered even while jobs fill
the daemon's workers) about once a second; its reply carries the shared settings, the
contours the daemon holds and a per-process `boot` id, so a restart is noticed even when it
was too quick to miss a beat.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from daemon.client import Client, DaemonUnavailable, DHIError, Reply

# Connection states shown on the status line.
CONNECTING, CONNECTED, RECONNECTING, DOWN = "connecting", "connected", "reconnecting", "down"


@dataclass
class StateEvent:
    state: str
    detail: str = ""
    snapshot: dict[str, Any] | None = None  # the settings_get reply, when connected
    restarted: bool = False  # a new daemon process answered (boot id changed)
    pushed: dict[str, Any] | None = None  # the settings this beat delivered, if any


@dataclass
class ProgressEvent:
    kind: str
    ticket: int
    fraction: float
    stage: str


@dataclass
class DoneEvent:
    kind: str
    ticket: int
    value: Any = None
    error: str | None = None  # a message for the user, when the task failed
    code: str | None = None  # the daemon's error code (bad_input, unknown_op, …)


class TaskAborted(Exception):
    """Raised inside a task when the user cancelled or the daemon went away."""


class TaskContext:
    """What a task sees: the job thread's client and helpers that honour cancel and restarts."""

    def __init__(self, link: DaemonLink, kind: str, ticket: int) -> None:
        self.link = link
        self.client = link._job_client()
        self.kind = kind
        self.ticket = ticket
        self.cancel = threading.Event()

    def progress(self, fraction: float, stage: str) -> None:
        self.link.events.put(ProgressEvent(self.kind, self.ticket, fraction, stage))

    def call(
        self,
        op: str,
        args: dict[str, Any] | None = None,
        buffers: list | tuple = (),
        timeout: float | None = None,
        report_progress: bool = False,
    ) -> Reply:
        """Send one request and wait for its reply in short slices, so that a cancel, a
        daemon restart or a daemon gone quiet ends the wait with a message, not a hang."""
        link = self.link
        boot = link.boot
        self.client.ensure_connected()
        rid = self.client.send(op, args or {}, buffers)
        limit = timeout or link.timeout
        deadline = time.monotonic() + limit
        while True:
            try:
                for event in self.client.events(rid, timeout=0.25):
                    if isinstance(event, Reply):
                        return event
                    if report_progress:
                        self.progress(event.fraction, event.stage)
                    self._check(rid, op, boot, deadline, limit)
            except DHIError as exc:
                if exc.code != "timeout":
                    raise
            self._check(rid, op, boot, deadline, limit)

    def _check(self, rid: str, op: str, boot: str | None, deadline: float, limit: float) -> None:
        """End the wait when the user cancelled, the daemon restarted or went quiet."""
        link = self.link
        if self.cancel.is_set():
            # If it finished or the daemon is gone, there is nothing left to cancel.
            with contextlib.suppress(DHIError):
                self.client.cancel(rid)
            raise TaskAborted("cancelled")
        if link.boot is not None and boot is not None and link.boot != boot:
            raise TaskAborted(
                f'the daemon restarted while "{op}" was running; its work was lost. '
                "Press Apply again."
            )
        if link.state == DOWN:
            raise TaskAborted(
                f'the daemon stopped answering while "{op}" was running. {link.start_hint()}'
            )
        if time.monotonic() > deadline:
            raise TaskAborted(f'"{op}" took longer than {limit:g} s; it was abandoned')


Task = Callable[[TaskContext], Any]


class DaemonLink:
    def __init__(self, endpoint: str | None, timeout: float = 300.0, beat: float = 1.0) -> None:
        from daemon.server import default_endpoint

        self.endpoint = endpoint or default_endpoint()
        self.timeout = timeout
        self.beat = beat
        self.events: queue.Queue[Any] = queue.Queue()
        self.state = CONNECTING
        self.boot: str | None = None
        self._tasks: queue.Queue[tuple[str, int, Task] | None] = queue.Queue()
        self._stop = threading.Event()
        self._ticket = 0
        self._current: TaskContext | None = None
        self._client: Client | None = None
        self._pending: dict[str, Any] | None = None
        self._pending_lock = threading.Lock()
        self._wake = threading.Event()
        self._threads = [
            threading.Thread(target=self._job_loop, name="dhi-applet-jobs", daemon=True),
            threading.Thread(target=self._beat_loop, name="dhi-applet-heartbeat", daemon=True),
        ]

    def start_hint(self) -> str:
        return f"Start it with `dhi serve --bind {self.endpoint}` (or `make serve`)."

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        self.cancel_current()
        self._tasks.put(None)
        for t in self._threads:
            t.join(timeout=2.0)

    # ---- jobs ---------------------------------------------------------------------------

    def submit(self, kind: str, task: Task) -> int:
        """Queue `task` for the job thread; its outcome comes back as a DoneEvent."""
        self._ticket += 1
        self._tasks.put((kind, self._ticket, task))
        return self._ticket

    def call(self, kind: str, op: str, args: dict[str, Any] | None = None, buffers=()) -> int:
        return self.submit(kind, lambda ctx: ctx.call(op, args, buffers))

    def cancel_current(self) -> None:
        current = self._current
        if current is not None:
            current.cancel.set()

    def _job_client(self) -> Client:
        if self._client is None:
            self._client = Client(self.endpoint, timeout=self.timeout, connect_timeout=2.0)
        return self._client

    def _job_loop(self) -> None:
        while not self._stop.is_set():
            item = self._tasks.get()
            if item is None:
                break
            kind, ticket, task = item
            ctx = TaskContext(self, kind, ticket)
            self._current = ctx
            try:
                value = task(ctx)
                self.events.put(DoneEvent(kind, ticket, value))
            except TaskAborted as exc:
                self._drop_client()
                self.events.put(DoneEvent(kind, ticket, error=str(exc), code="aborted"))
            except DaemonUnavailable as exc:
                self._drop_client()
                self.events.put(DoneEvent(kind, ticket, error=exc.message, code=exc.code))
            except DHIError as exc:
                if exc.code in ("timeout", "unavailable"):
                    self._drop_client()
                self.events.put(DoneEvent(kind, ticket, error=exc.message, code=exc.code))
            except Exception as exc:  # noqa: BLE001 - a task's bug must not kill the thread
                self.events.put(
                    DoneEvent(kind, ticket, error=f"{type(exc).__name__}: {exc}", code="internal")
                )
            finally:
                self._current = None
        self._drop_client()

    def _drop_client(self) -> None:
        # A fresh socket after trouble: no stale replies, and a ping before the next send.
        if self._client is not None:
            self._client.close()
            self._client = None

    # ---- heartbeat ----------------------------------------------------------------------

    def push_settings(self, settings: dict[str, Any]) -> None:
        """Send these settings with the next beat (the latest wins; retried until delivered).

        Pushing rides on the heartbeat, not the job thread, so dragging the light reaches the
        daemon (and GIMP) at once even while a long hatch job is running."""
        with self._pending_lock:
            self._pending = dict(settings)
        self._wake.set()

    def has_pending(self) -> bool:
        with self._pending_lock:
            return self._pending is not None

    def _take_pending(self) -> dict[str, Any] | None:
        with self._pending_lock:
            pending, self._pending = self._pending, None
            return pending

    def _restore_pending(self, pending: dict[str, Any]) -> None:
        with self._pending_lock:
            if self._pending is None:  # unless a newer change arrived meanwhile
                self._pending = pending

    def _beat_loop(self) -> None:
        client: Client | None = None
        failures = 0
        op = "settings_get"
        while not self._stop.is_set():
            t0 = time.monotonic()
            if client is None:
                client = Client(self.endpoint, timeout=2.0, connect_timeout=1.0)
            self._wake.clear()  # before taking, so a push made from now on wakes the next wait
            pending = self._take_pending() if op == "settings_get" else None
            try:
                try:
                    if pending is not None:
                        reply = client.call("settings_set", pending, timeout=2.0)
                    else:
                        reply = client.call(op, timeout=2.0)
                except DHIError as exc:
                    if exc.code == "bad_input" and pending is not None:
                        # The daemon refused these settings: say so, and do not retry them.
                        self.events.put(DoneEvent("settings", 0, error=exc.message, code=exc.code))
                        pending = None
                        reply = client.call(op, timeout=2.0)
                    elif exc.code == "unknown_op":
                        op = "ping"  # a daemon without the settings ops: still show it is up
                        pending = None
                        reply = client.call(op, timeout=2.0)
                    else:
                        raise
                snapshot = reply.result if op == "settings_get" else None
                boot = snapshot.get("boot") if snapshot else None
                restarted = self.boot is not None and boot is not None and boot != self.boot
                if boot is not None:
                    self.boot = boot
                self.state = CONNECTED
                failures = 0
                self.events.put(
                    StateEvent(CONNECTED, self.endpoint, snapshot, restarted, pushed=pending)
                )
            except DHIError as exc:
                if pending is not None:
                    self._restore_pending(pending)
                client.close()
                client = None
                op = "settings_get"  # the next daemon to answer may know it
                failures += 1
                # One missed beat is "reconnecting"; three in a row, the daemon is down.
                was_up = self.state in (CONNECTED, RECONNECTING)
                self.state = RECONNECTING if was_up and failures < 3 else DOWN
                detail = exc.message if self.state == DOWN else self.endpoint
                self.events.put(StateEvent(self.state, detail))
            # Sleep until the next beat, or until a settings push (at most ten a second).
            self._wake.wait(max(0.0, self.beat - (time.monotonic() - t0)))
            self._stop.wait(max(0.0, 0.1 - (time.monotonic() - t0)))
        if client is not None:
            client.close()
