"""Client library for the DHI daemon (protocol v1 over a DEALER socket).

    with Client() as dhi:
        print(dhi.call("ping").result)
        for event in dhi.stream("sleep", {"seconds": 1}):
            print(event)            # Progress(...) events, then the final Reply

`call` blocks; `stream` iterates progress events and ends with the reply.
Errors from the daemon raise `DHIError` (with `.code`, and `.retry_after` on `busy`); a
daemon that does not answer raises `DaemonUnavailable`, whose message says how to start one.

Studio mode (docs/studio.md):
- **Endpoint list with failover.** `Client("tcp://a:5555,tcp://b:5555")` (or a list, or
  `endpoints` in the config file) tries the daemons in order and keeps the first that answers.
- **CURVE.** A remote (non-loopback) daemon needs its public key and this client's key pair:
  `Client(..., server_key=PATH_OR_Z85, client_key=SECRET_KEY_FILE)`, or from the config
  (`$DHI_SERVER_KEY`, `$DHI_CLIENT_KEY`, or `server_key`/`client_key` in
  `$DHI_CLIENT_CONFIG`, default `~/.config/dhi/client.toml`). Keys from the config are used
  for non-loopback endpoints; keys given to the constructor for every endpoint.
- **Compression.** `Client(..., compress="auto"|"zstd"|"zlib"|"off")` (else `$DHI_COMPRESS`,
  else `compress` in the config file, else "auto"). "auto" compresses image buffers, and asks
  for compressed results, only on non-loopback TCP endpoints, where bandwidth is scarce; on
  loopback and ipc, encoding costs more than copying (benchmarks/bench_studio.py).
"""

from __future__ import annotations

import os
import time
import tomllib
import uuid
from collections import defaultdict, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zmq
from zmq.utils.monitor import recv_monitor_message

from daemon import security
from daemon.protocol import ProtocolError, available_codecs, build_request, parse_reply
from daemon.server import default_endpoint


class DHIError(Exception):
    def __init__(
        self, code: str, message: str, rid: str | None = None, retry_after: float | None = None
    ) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.id = rid
        self.retry_after = retry_after


class DaemonUnavailable(DHIError):
    def __init__(self, endpoint: str, waited: float, reason: str = "") -> None:
        hint = f"dhi serve --bind {endpoint.split(',')[0]}"
        why = (
            reason
            or f"no DHI daemon answered at {endpoint} within {waited:g} s. "
            f"Start one with `{hint}` (or `make serve` in a DHI checkout)."
        )
        super().__init__("unavailable", why)
        self.endpoint = endpoint


class ClientConfigError(DHIError):
    """Keys or endpoints that cannot be used; the message says what to fix."""

    def __init__(self, message: str) -> None:
        super().__init__("config", message)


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


# ---- configuration ---------------------------------------------------------------------------


@dataclass
class ClientKeys:
    server_public: bytes
    public: bytes
    secret: bytes


def config_path() -> Path:
    return Path(os.environ.get("DHI_CLIENT_CONFIG", "~/.config/dhi/client.toml")).expanduser()


def read_config() -> dict[str, Any]:
    """The client config file (TOML), {} if there is none."""
    path = config_path()
    if not path.is_file():
        return {}
    try:
        return tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ClientConfigError(f"client config {path} cannot be read: {exc}") from None


def parse_endpoints(endpoint: str | list[str] | tuple[str, ...] | None) -> list[str]:
    if endpoint is None:
        endpoints = read_config().get("endpoints")
        if endpoints and "DHI_ENDPOINT" not in os.environ:
            endpoint = endpoints
        else:
            endpoint = default_endpoint()
    items = endpoint.split(",") if isinstance(endpoint, str) else list(endpoint)
    out = [e.strip() for e in items if e and e.strip()]
    if not out:
        raise ClientConfigError("no daemon endpoint given (e.g. tcp://127.0.0.1:5555)")
    return out


def _server_public(value: str) -> bytes:
    raw = value.strip()
    if len(raw) == security.KEY_LEN and not Path(raw).expanduser().exists():
        return security._check_key_text(raw.encode(), Path("server_key"), "public")
    return security.load_public(Path(raw).expanduser())


def load_keys(server_key: str | None, client_key: str | None, where: str) -> ClientKeys | None:
    """Both keys, or None when neither is set; a clear error when only one is."""
    if not server_key and not client_key:
        return None
    if not server_key or not client_key:
        missing = "server_key (the daemon's server.key)" if not server_key else "client_key"
        raise ClientConfigError(
            f"CURVE needs both the daemon's public key and this client's key pair; {missing} "
            f"is not set ({where}). Make a pair with `dhi keys new --out DIR --name NAME`."
        )
    try:
        server_public = _server_public(server_key)
        public, secret = security.load_secret(Path(client_key).expanduser())
    except security.KeyFileError as exc:
        raise ClientConfigError(str(exc)) from None
    return ClientKeys(server_public, public, secret)


COMPRESS_MODES = ("auto", "zstd", "zlib", "off")


def compress_mode(value: str | None) -> str:
    """The compression setting: the argument, else $DHI_COMPRESS, else the config's."""
    where = "the compress argument"
    if value is None:
        value, where = os.environ.get("DHI_COMPRESS") or None, "$DHI_COMPRESS"
    if value is None:
        value, where = read_config().get("compress", "auto"), f"compress in {config_path()}"
    if value not in COMPRESS_MODES:
        raise ClientConfigError(
            f"{where} is {value!r}; it must be one of {', '.join(COMPRESS_MODES)}"
        )
    if value == "zstd" and "zstd" not in available_codecs():
        raise ClientConfigError(
            f"{where} asks for zstd, but the zstandard package is not installed "
            '(pip install zstandard), or use compress = "zlib"'
        )
    return value


def codec_for(mode: str, endpoint: str) -> str | None:
    """The codec for requests to `endpoint` under `mode` (None = raw)."""
    if mode == "off":
        return None
    if mode == "auto":  # remote TCP only: ipc and loopback copy faster than they encode
        remote = endpoint.startswith("tcp://") and not security.is_loopback(endpoint)
        return available_codecs()[0] if remote else None
    return mode


def configured_keys() -> ClientKeys | None:
    cfg = read_config()
    server_key = os.environ.get("DHI_SERVER_KEY") or cfg.get("server_key")
    client_key = os.environ.get("DHI_CLIENT_KEY") or cfg.get("client_key")
    return load_keys(server_key, client_key, f"$DHI_SERVER_KEY/$DHI_CLIENT_KEY or {config_path()}")


HANDSHAKE_EVENTS = (
    zmq.EVENT_HANDSHAKE_SUCCEEDED
    | zmq.EVENT_HANDSHAKE_FAILED_AUTH
    | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
    | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
)


class Client:
    def __init__(
        self,
        endpoint: str | list[str] | None = None,
        timeout: float = 60.0,
        connect_timeout: float = 5.0,
        context: zmq.Context | None = None,
        server_key: str | None = None,
        client_key: str | None = None,
        busy_retries: int = 0,
        compress: str | None = None,
    ) -> None:
        self.endpoints = parse_endpoints(endpoint)
        self.compress = compress_mode(compress)
        self.endpoint = self.endpoints[0]
        self.timeout = timeout
        self.connect_timeout = connect_timeout
        self.busy_retries = busy_retries
        self.ctx = context or zmq.Context.instance()
        self._explicit_keys = load_keys(server_key, client_key, "the Client arguments")
        self._config_keys: ClientKeys | None = None
        if self._explicit_keys is None and not all(map(security.is_loopback, self.endpoints)):
            self._config_keys = configured_keys()
        self._sock: zmq.Socket | None = None
        self._monitor: zmq.Socket | None = None
        self._curve = False
        self._inbox: dict[str, deque[list[bytes]]] = defaultdict(deque)
        self._checked = False

    @property
    def codec(self) -> str | None:
        """The codec for requests to the endpoint in use (None = raw)."""
        return codec_for(self.compress, self.endpoint)

    # ---- connection ---------------------------------------------------------------------

    def _keys_for(self, endpoint: str) -> ClientKeys | None:
        if self._explicit_keys is not None:
            return self._explicit_keys
        if security.is_loopback(endpoint):
            return None
        if self._config_keys is None:
            raise ClientConfigError(
                f"{endpoint} is not a loopback address, so the daemon there requires CURVE: "
                "set DHI_SERVER_KEY (the daemon's server.key) and DHI_CLIENT_KEY (your "
                f".key_secret), or server_key/client_key in {config_path()}; make your pair "
                "with `dhi keys new --out DIR --name NAME` (see docs/studio.md)"
            )
        return self._config_keys

    def _socket(self) -> zmq.Socket:
        if self._sock is None:
            sock = self.ctx.socket(zmq.DEALER)
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.IMMEDIATE, 1)  # don't queue for a peer that is not there
            keys = self._keys_for(self.endpoint)
            self._curve = keys is not None
            if keys is not None:
                security.secure_client_socket(sock, keys.server_public, keys.public, keys.secret)
            # Handshake events tell "no daemon" from "a daemon that will not talk to us".
            self._monitor = sock.get_monitor_socket(HANDSHAKE_EVENTS)
            sock.connect(self.endpoint)
            self._sock = sock
        return self._sock

    def _handshake_failure(self) -> str:
        """Why the connection is not up, from the socket monitor ("" if unknown)."""
        if self._monitor is None:
            return ""
        auth_failed = other_failed = False
        while self._monitor.poll(0):
            event = recv_monitor_message(self._monitor)["event"]
            auth_failed |= event == zmq.EVENT_HANDSHAKE_FAILED_AUTH
            other_failed |= event in (
                zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL,
                zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL,
            )
        if auth_failed:
            return (
                f"the daemon at {self.endpoint} refused this client's key at the CURVE "
                "handshake: it is not authorised there. Send your public key (NAME.key) to "
                "the daemon's admin, who runs `dhi keys authorise NAME.key`."
            )
        if other_failed and not self._curve:
            return (
                f"the daemon at {self.endpoint} requires CURVE keys (a studio daemon): give "
                "its server.key and your key pair (--server-key/--client-key, "
                "DHI_SERVER_KEY/DHI_CLIENT_KEY, or client.toml; see docs/studio.md)."
            )
        if other_failed:
            return (
                f"the CURVE handshake with {self.endpoint} failed: the server key this "
                "client uses is probably not that daemon's (get its current server.key)."
            )
        return ""

    def _unavailable(self, waited: float) -> DaemonUnavailable:
        why = self._handshake_failure()
        if not why and self._curve:
            why = (
                f"no DHI daemon answered at {self.endpoint} within {waited:g} s over CURVE: "
                "either none runs there, the server key is not that daemon's, or this "
                "client's key is not authorised (`dhi keys authorise NAME.key` on the daemon)."
            )
        return DaemonUnavailable(self.endpoint, waited, why)

    def _reset(self) -> None:
        if self._sock is not None:
            if self._monitor is not None:
                self._sock.disable_monitor()
                self._monitor.close(linger=0)
                self._monitor = None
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
        """Ping each endpoint in turn and keep the first that answers (failover)."""
        if self._checked:
            return
        failures: list[DaemonUnavailable] = []
        for endpoint in self.endpoints:
            self.endpoint = endpoint
            self._checked = True
            try:
                rid = self.send("ping")
                self._wait_final(rid, self.connect_timeout, None, unavailable=True)
                return
            except DaemonUnavailable as exc:
                self._reset()
                failures.append(exc)
            except BaseException:
                self._reset()
                raise
        self.endpoint = self.endpoints[0]
        if len(failures) == 1:
            raise failures[0]
        lines = "; ".join(f"{e.endpoint}: {e.message}" for e in failures)
        raise DaemonUnavailable(",".join(self.endpoints), self.connect_timeout, lines)

    # ---- requests -----------------------------------------------------------------------

    def send(
        self,
        op: str,
        args: dict[str, Any] | None = None,
        buffers: Buffers = (),
        rid: str | None = None,
    ) -> str:
        rid = rid or uuid.uuid4().hex
        sock = self._socket()
        accept = available_codecs() if self.codec else ()
        frames = build_request(rid, op, args or {}, list(buffers), self.codec, accept)
        deadline = time.monotonic() + self.connect_timeout
        while True:  # with IMMEDIATE, send blocks until a connection exists
            try:
                sock.send_multipart(frames, flags=zmq.NOBLOCK, copy=False)
                return rid
            except zmq.Again:
                if time.monotonic() > deadline:
                    err = self._unavailable(self.connect_timeout)
                    self._reset()
                    raise err from None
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
                    raise self._unavailable(timeout)
                raise DHIError("timeout", f"no reply to request {rid} within {timeout:g} s", rid)
            try:
                header, buffers = parse_reply(frames)
            except ProtocolError as exc:
                self._inbox.pop(rid, None)
                raise DHIError(
                    "bad_reply", f"the daemon's reply cannot be read: {exc}", rid
                ) from None
            event = header.get("event")
            if event == "progress":
                yield Progress(
                    rid, float(header.get("fraction", 0.0)), str(header.get("stage", ""))
                )
                continue
            self._inbox.pop(rid, None)
            if event == "error":
                err = header.get("error") or {}
                retry = err.get("retry_after")
                raise DHIError(
                    err.get("code", "internal"),
                    err.get("message", ""),
                    rid,
                    float(retry) if isinstance(retry, int | float) else None,
                )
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
        busy_retries: int | None = None,
    ) -> Reply:
        """One request, waited for. On `busy` it retries up to `busy_retries` times (default:
        the client's), sleeping the daemon's retry-after hint in between."""
        retries = self.busy_retries if busy_retries is None else busy_retries
        while True:
            self.ensure_connected()
            rid = self.send(op, args, buffers)
            try:
                return self._wait_final(rid, timeout, on_progress)
            except DHIError as exc:
                if exc.code == "busy" and retries > 0:
                    retries -= 1
                    time.sleep(exc.retry_after if exc.retry_after is not None else 0.5)
                    continue
                if exc.code == "timeout" and len(self.endpoints) > 1:
                    self._reset()  # the next call tries the endpoint list again
                raise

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

    def stats(self) -> dict[str, Any]:
        return self.call("stats").result
