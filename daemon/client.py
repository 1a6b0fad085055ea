"""Client library for the DHI daemon (protocol v1 over a DEALER socket).

    with Client() as dhi:
        print(dhi.call("ping").result)
        for event in dhi.stream("sleep", {"seconds": 1}):
            print(event)            # Progress(...) events, then the final Reply

`call` blocks; `stream` iterates progress events and ends with the reply.
Errors from the daemon raise `DHIError` (with `.code`); a daemon that does not
answer raises `DaemonUnavailable`, whose message says how to start one.
"""

from __future__ import annotations

import time
import uuid
from collections import defaultdict, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zmq

from daemon.protocol import build_request, parse_reply
from daemon.server import default_endpoint


class DHIError(Exception):
    def __init__(self, code: str, message: str, rid: str | None = None) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.id = rid


class DaemonUnavailable(DHIError):
    def __init__(self, endpoint: str, waited: float) -> None:
        hint = f"dhi serve --bind {endpoint}"
        super().__init__(
            "unavailable",
            f"no DHI daemon answered at {endpoint} within {waited:g} s. "
            f"Start one with `{hint}` (or `make serve` in a DHI checkout).",
        )
        self.endpoint = endpoint


@dataclass
class Progress:
    id: str
    fraction: float
    stage: str


@dataclass
class Reply:
    id: str
    result: dict[str, Any]
    buffers: dict[str, np.ndarray] = field(default_factory=dict)


Buffers = list[tuple[str, np.ndarray]] | tuple[()]


class Client:
    def __init__(
        self,
        endpoint: str | None = None,
        timeout: float = 60.0,
        connect_timeout: float = 5.0,
        context: zmq.Context | None = None,
    ) -> None:
        self.endpoint = endpoint or default_endpoint()
        self.timeout = timeout
        self.connect_timeout = connect_timeout
        self.ctx = context or zmq.Context.instance()
        self._sock: zmq.Socket | None = None
        self._inbox: dict[str, deque[list[bytes]]] = defaultdict(deque)
        self._checked = False

    # ---- connection ---------------------------------------------------------------------

    def _socket(self) -> zmq.Socket:
        if self._sock is None:
            sock = self.ctx.socket(zmq.DEALER)
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.IMMEDIATE, 1)  # don't queue for a peer that is not there
            sock.connect(self.endpoint)
            self._sock = sock
        return self._sock

    def _reset(self) -> None:
        if self._sock is not None:
            self._sock.close(linger=0)
        self._sock = None
        self._inbox.clear()
        self._checked = False

    def close(self) -> None:
        self._reset()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def ensure_connected(self) -> None:
        """Ping once, so a missing daemon fails fast with a useful message."""
        if self._checked:
            return
        self._checked = True
        try:
            rid = self.send("ping")
            self._wait_final(rid, self.connect_timeout, None, unavailable=True)
        except BaseException:
            self._reset()
            raise

    # ---- requests -----------------------------------------------------------------------

    def send(
        self,
        op: str,
        args: dict[str, Any] | None = None,
        buffers: Buffers = (),
        rid: str | None = None,
    ) -> str:
        rid = rid or uuid.uuid4().hex
        frames = build_request(rid, op, args or {}, list(buffers))
        sock = self._socket()
        deadline = time.monotonic() + self.connect_timeout
        while True:  # with IMMEDIATE, send blocks until a connection exists
            try:
                sock.send_multipart(frames, flags=zmq.NOBLOCK, copy=False)
                return rid
            except zmq.Again:
                if time.monotonic() > deadline:
                    self._reset()
                    raise DaemonUnavailable(self.endpoint, self.connect_timeout) from None
                time.sleep(0.01)

    def _next(self, rid: str, timeout: float) -> list[bytes] | None:
        if self._inbox[rid]:
            return self._inbox[rid].popleft()
        sock = self._socket()
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not sock.poll(int(left * 1000) + 1):
                if time.monotonic() >= deadline:
                    return None
                continue
            frames = [f.buffer for f in sock.recv_multipart(copy=False)]
            header, _ = parse_reply(frames[:1])
            got = header.get("id")
            if got == rid:
                return frames
            if got is not None:
                self._inbox[got].append(frames)

    def events(
        self, rid: str, timeout: float | None = None, unavailable: bool = False
    ) -> Iterator[Progress | Reply]:
        """Progress events for request `rid`, then its Reply; raises DHIError on an error."""
        timeout = self.timeout if timeout is None else timeout
        while True:
            frames = self._next(rid, timeout)
            if frames is None:
                self._inbox.pop(rid, None)
                if unavailable:
                    raise DaemonUnavailable(self.endpoint, timeout)
                raise DHIError("timeout", f"no reply to request {rid} within {timeout:g} s", rid)
            header, buffers = parse_reply(frames)
            event = header.get("event")
            if event == "progress":
                yield Progress(
                    rid, float(header.get("fraction", 0.0)), str(header.get("stage", ""))
                )
                continue
            self._inbox.pop(rid, None)
            if event == "error":
                err = header.get("error") or {}
                raise DHIError(err.get("code", "internal"), err.get("message", ""), rid)
            yield Reply(rid, header.get("result") or {}, buffers)
            return

    def _wait_final(
        self,
        rid: str,
        timeout: float | None,
        on_progress: Callable[[Progress], None] | None,
        unavailable: bool = False,
    ) -> Reply:
        for event in self.events(rid, timeout, unavailable):
            if isinstance(event, Reply):
                return event
            if on_progress is not None:
                on_progress(event)
        raise AssertionError("unreachable")

    def call(
        self,
        op: str,
        args: dict[str, Any] | None = None,
        buffers: Buffers = (),
        timeout: float | None = None,
        on_progress: Callable[[Progress], None] | None = None,
    ) -> Reply:
        self.ensure_connected()
        rid = self.send(op, args, buffers)
        return self._wait_final(rid, timeout, on_progress)

    def stream(
        self,
        op: str,
        args: dict[str, Any] | None = None,
        buffers: Buffers = (),
        timeout: float | None = None,
    ) -> Iterator[Progress | Reply]:
        self.ensure_connected()
        rid = self.send(op, args, buffers)
        yield from self.events(rid, timeout)

    def cancel(self, target: str) -> Reply:
        rid = self.send("cancel", {"target": target})
        return self._wait_final(rid, self.connect_timeout, None)

    def ping(self) -> dict[str, Any]:
        return self.call("ping").result

    def info(self) -> dict[str, Any]:
        return self.call("info").result
