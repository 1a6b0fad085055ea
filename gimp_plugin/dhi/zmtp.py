"""A small ZMTP 3.1 DEALER client in pure Python (standard library only).

GIMP bundles its own Python on Windows and macOS, where pyzmq is usually absent,
so the plug-in carries this client, written from the ZMTP specifications
(rfc.zeromq.org 23/ZMTP for 3.0 and 37/ZMTP for 3.1). It implements what a
DEALER talking to the daemon's ROUTER needs and nothing more:

- the 64-byte greeting (signature, version 3.1, mechanism "NULL", as-server 0);
- the NULL mechanism: a READY command carrying the Socket-Type property "DEALER",
  and a check that the peer's READY says "ROUTER" (or another DEALER-compatible type);
- multipart messages with short (1-byte size) and long (8-byte size) frames;
- PING commands answered with PONG (the daemon sets ZMQ_HEARTBEAT_IVL and drops peers
  that stay silent), and an ERROR command reported as such.

A background reader thread answers PINGs even while the caller is busy (reading a
layer, writing pixels), so the daemon never mistakes a busy GIMP for a dead one.
Every wait has a timeout; a closed connection raises `ConnectionLost` at once.
"""

from __future__ import annotations

import contextlib
import queue
import socket
import struct
import threading
import time
from collections.abc import Sequence

__all__ = ["ConnectionLost", "HandshakeError", "ZmtpDealer", "parse_endpoint"]

# Frame flags (23/ZMTP "Framing").
FLAG_MORE = 0x01
FLAG_LONG = 0x02
FLAG_COMMAND = 0x04

SIGNATURE_HEAD = b"\xff" + b"\x00" * 8 + b"\x7f"
VERSION = (3, 1)
MECHANISM = b"NULL".ljust(20, b"\x00")

# Peers a DEALER may talk to (23/ZMTP "Socket Types").
DEALER_PEERS = {b"ROUTER", b"DEALER", b"REP"}


class ZmtpError(OSError):
    """Base class: something went wrong on the wire."""


class HandshakeError(ZmtpError):
    """The peer is not a ZMTP 3 socket we can talk to (wrong version, mechanism or type)."""


class ConnectionLost(ZmtpError):
    """The peer closed the connection, or it broke."""


def parse_endpoint(endpoint: str) -> tuple[int, object]:
    """`tcp://host:port` or `ipc:///path` -> (address family, socket address)."""
    if endpoint.startswith("tcp://"):
        rest = endpoint[len("tcp://") :]
        host, sep, port = rest.rpartition(":")
        if not sep or not port.isdigit() or not host:
            raise ValueError(f"endpoint {endpoint!r} must look like tcp://127.0.0.1:5555")
        if host in ("*", "0.0.0.0"):
            host = "127.0.0.1"  # a bind address; connect to this machine
        host = host.strip("[]")
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        return family, (host, int(port))
    if endpoint.startswith("ipc://"):
        if not hasattr(socket, "AF_UNIX"):
            raise ValueError("ipc:// endpoints need Unix sockets; use tcp://127.0.0.1:PORT")
        return socket.AF_UNIX, endpoint[len("ipc://") :]
    raise ValueError(f"endpoint {endpoint!r} must start with tcp:// or ipc://")


def encode_frame(body: bytes, flags: int = 0) -> bytes:
    """One frame: flags, then a 1-byte size (short) or an 8-byte big-endian size (long)."""
    n = len(body)
    if n <= 255:
        return struct.pack("!BB", flags, n) + body
    return struct.pack("!BQ", flags | FLAG_LONG, n) + body


def encode_command(name: bytes, data: bytes = b"") -> bytes:
    return encode_frame(bytes([len(name)]) + name + data, FLAG_COMMAND)


def encode_properties(props: dict[bytes, bytes]) -> bytes:
    """Metadata as in READY: name-size(1) name value-size(4, big-endian) value."""
    out = bytearray()
    for name, value in props.items():
        out += bytes([len(name)]) + name + struct.pack("!I", len(value)) + value
    return bytes(out)


def decode_properties(data: bytes) -> dict[bytes, bytes]:
    props: dict[bytes, bytes] = {}
    i = 0
    while i < len(data):
        n = data[i]
        name = data[i + 1 : i + 1 + n]
        i += 1 + n
        if i + 4 > len(data):
            raise HandshakeError("malformed READY metadata from the peer")
        (size,) = struct.unpack("!I", data[i : i + 4])
        i += 4
        if i + size > len(data):
            raise HandshakeError("malformed READY metadata from the peer")
        props[name.lower()] = data[i : i + size]
        i += size
    return props


def greeting() -> bytes:
    """Signature(10) version(2) mechanism(20) as-server(1) filler(31) = 64 bytes."""
    return SIGNATURE_HEAD + bytes(VERSION) + MECHANISM + b"\x00" + b"\x00" * 31


class ZmtpDealer:
    """A connected DEALER socket: `send(frames)`, `recv(timeout)`, `close()`.

    `last_heard` is the monotonic time of the last bytes from the peer (PINGs count),
    so callers can tell a slow daemon from a vanished one.
    """

    def __init__(self, endpoint: str, timeout: float = 5.0, max_frame: int = 1 << 31) -> None:
        self.endpoint = endpoint
        self.max_frame = max_frame
        family, addr = parse_endpoint(endpoint)
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.settimeout(timeout)
        try:
            sock.connect(addr)
            if family != getattr(socket, "AF_UNIX", None):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with contextlib.suppress(OSError):  # fewer wake-ups for multi-MB images
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            self._sock = sock
            self._send_lock = threading.Lock()
            self._handshake(timeout)
        except BaseException:
            sock.close()
            raise
        self.last_heard = time.monotonic()
        self.pings = 0  # PINGs answered, for tests and diagnostics
        self._inbox: queue.Queue[list[bytes] | BaseException] = queue.Queue()
        self._closed = threading.Event()
        sock.settimeout(None)  # the reader blocks; waits are bounded in recv()
        self._reader = threading.Thread(target=self._read_loop, name="zmtp-reader", daemon=True)
        self._reader.start()

    # ---- handshake ----------------------------------------------------------------------

    def _recv_exact(self, n: int) -> bytes | bytearray:
        """Exactly n bytes, received straight into one buffer (no re-copying of big frames)."""
        buf = bytearray(n)
        view = memoryview(buf)
        got = 0
        while got < n:
            try:
                k = self._sock.recv_into(view[got:], n - got)
            except TimeoutError:
                raise ConnectionLost(f"{self.endpoint} stopped answering mid-message") from None
            except OSError as exc:
                raise ConnectionLost(f"connection to {self.endpoint} broke: {exc}") from None
            if k == 0:
                raise ConnectionLost(f"{self.endpoint} closed the connection")
            got += k
        return buf

    def _handshake(self, timeout: float) -> None:
        self._sock.sendall(greeting())
        peer = self._recv_exact(64)
        if peer[0] != 0xFF or not peer[9] & 0x01:
            raise HandshakeError(f"{self.endpoint} is not a ZeroMQ socket (bad signature)")
        major, minor = peer[10], peer[11]
        if major < 3:
            raise HandshakeError(f"{self.endpoint} speaks ZMTP {major}.{minor}; we need 3.x")
        if peer[12:32].rstrip(b"\x00") != b"NULL":
            mech = peer[12:32].rstrip(b"\x00").decode("ascii", "replace")
            raise HandshakeError(f"{self.endpoint} wants security mechanism {mech}; we use NULL")
        self.peer_version = (major, minor)
        ready = encode_properties({b"Socket-Type": b"DEALER"})
        self._sock.sendall(encode_command(b"READY", ready))
        flags, body = self._read_frame()
        if not flags & FLAG_COMMAND:
            raise HandshakeError(f"{self.endpoint} sent a message before READY")
        name, data = self._split_command(body)
        if name == b"ERROR":
            reason = data[1 : 1 + data[0]].decode("utf-8", "replace") if data else ""
            raise HandshakeError(f"{self.endpoint} refused the handshake: {reason}")
        if name != b"READY":
            raise HandshakeError(f"{self.endpoint} sent {name!r} instead of READY")
        peer_type = decode_properties(data).get(b"socket-type", b"")
        if peer_type not in DEALER_PEERS:
            raise HandshakeError(
                f"{self.endpoint} is a {peer_type.decode('ascii', 'replace')} socket; "
                "a DEALER needs a ROUTER"
            )

    # ---- framing ------------------------------------------------------------------------

    def _read_frame(self) -> tuple[int, bytes | bytearray]:
        head = self._recv_exact(2)
        flags = head[0]
        if flags & 0xF8:
            raise ConnectionLost(f"{self.endpoint} sent a frame with reserved flag bits set")
        if flags & FLAG_LONG:
            (size,) = struct.unpack("!Q", head[1:2] + self._recv_exact(7))
        else:
            size = head[1]
        if size > self.max_frame:
            raise ConnectionLost(f"{self.endpoint} sent a {size}-byte frame; too large")
        return flags, self._recv_exact(size) if size else b""

    @staticmethod
    def _split_command(body: bytes | bytearray) -> tuple[bytes, bytes]:
        body = bytes(body)  # commands are tiny; bytes keep them hashable
        if not body or len(body) < 1 + body[0]:
            raise ConnectionLost("malformed command frame from the peer")
        n = body[0]
        return body[1 : 1 + n], body[1 + n :]

    def _read_loop(self) -> None:
        parts: list[bytes] = []
        try:
            while not self._closed.is_set():
                flags, body = self._read_frame()
                self.last_heard = time.monotonic()
                if flags & FLAG_COMMAND:
                    self._on_command(body)
                    continue
                parts.append(body)
                if not flags & FLAG_MORE:
                    self._inbox.put(parts)
                    parts = []
        except BaseException as exc:  # noqa: BLE001 - handed to the waiting caller
            if not self._closed.is_set():
                self._inbox.put(exc if isinstance(exc, ZmtpError) else ConnectionLost(str(exc)))

    def _on_command(self, body: bytes) -> None:
        name, data = self._split_command(body)
        if name == b"PING":
            # 37/ZMTP: PING = TTL(2 bytes) + context(0..16 bytes); PONG echoes the context.
            self.pings += 1
            self._write(encode_command(b"PONG", data[2:18]))
        elif name == b"ERROR":
            reason = data[1 : 1 + data[0]].decode("utf-8", "replace") if data else ""
            raise ConnectionLost(f"{self.endpoint} reported an error: {reason}")
        # PONG and unknown commands are ignored, as the spec allows.

    # ---- public API ---------------------------------------------------------------------

    def _write(self, data: bytes | Sequence[bytes]) -> None:
        with self._send_lock:
            try:
                if isinstance(data, bytes | bytearray):
                    self._sock.sendall(data)
                else:
                    for chunk in data:
                        self._sock.sendall(chunk)
            except OSError as exc:
                raise ConnectionLost(f"cannot send to {self.endpoint}: {exc}") from None

    def send(self, frames: Sequence[bytes]) -> None:
        """Send one multipart message. Big frames go out without being copied together."""
        if not frames:
            raise ValueError("a message needs at least one frame")
        if self._closed.is_set():
            raise ConnectionLost(f"the connection to {self.endpoint} is closed")
        chunks: list[bytes] = []
        last = len(frames) - 1
        for i, frame in enumerate(frames):
            flags = 0 if i == last else FLAG_MORE
            n = len(frame)
            if n <= 255:
                chunks.append(struct.pack("!BB", flags, n) + bytes(frame))
            else:
                chunks.append(struct.pack("!BQ", flags | FLAG_LONG, n))
                chunks.append(frame)
        self._write(chunks)

    def recv(self, timeout: float) -> list[bytes] | None:
        """The next message, or None after `timeout` seconds; raises ConnectionLost."""
        try:
            item = self._inbox.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return None
        if isinstance(item, BaseException):
            self._inbox.put(item)  # every later call sees the same failure
            raise item
        return item

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        with contextlib.suppress(OSError):
            self._sock.shutdown(socket.SHUT_RDWR)
        self._sock.close()
        self._reader.join(timeout=1.0)

    def __enter__(self) -> ZmtpDealer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
