"""DHI protocol v1 client for the GIMP plug-in: standard library only, pyzmq if present.

The daemon's own client (daemon/client.py) needs numpy and pyzmq; GIMP's Python on
Windows and macOS has neither. This one speaks the same protocol (daemon/PROTOCOL.md)
over either transport:

- `PyzmqTransport` when `import zmq` works (Linux distributions usually have it);
- `ZmtpTransport`, the pure-Python ZMTP 3.1 DEALER in zmtp.py, otherwise.

Buffers are `Buffer(name, dtype, shape, data: bytes)`; no numpy. Every wait is bounded:
`connect_timeout` for the first answer, `timeout` for a whole job, and `liveness` for
silence from a daemon that was answering (its heartbeats stop when it dies).

Studio mode (docs/studio.md): a daemon on a non-loopback address speaks only CurveZMQ.
The keys come from the same config as the CLI's and the Tk applet's: `$DHI_SERVER_KEY`
(the daemon's server.key, or its 40-character Z85 text) and `$DHI_CLIENT_KEY` (this
artist's .key_secret), else `server_key`/`client_key` in `$DHI_CLIENT_CONFIG` (default
~/.config/dhi/client.toml); or `Client(server_key=..., client_key=...)` for any endpoint.
CURVE needs pyzmq (libzmq does the crypto); the ZMTP fallback refuses remote endpoints,
saying why and how to fix it, rather than sending a drawing in the clear.

Compression (PROTOCOL.md, "Compressed buffers"): `Client(compress="auto"|"zstd"|"zlib"|"off")`,
else `$DHI_COMPRESS`, else `compress` in the client config, else "auto": image buffers are
compressed, and compressed results asked for, only on non-loopback TCP endpoints. zstd when
GIMP's Python has the zstandard package, else the standard library's zlib.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import math
import os
import stat
import sys
import time
import uuid
import zlib
from collections import defaultdict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

try:  # a module inside the package (tests) or a file next to dhi.py (inside GIMP)
    from . import zmtp
except ImportError:  # pragma: no cover - exercised inside GIMP
    import zmtp  # type: ignore[no-redef]

PROTOCOL = 1
DEFAULT_ENDPOINT = "tcp://127.0.0.1:5555"
ITEMSIZE = {"uint8": 1, "float32": 4}

try:  # optional here: GIMP's Python often lacks it, and zlib always works
    import zstandard as _zstd
except ImportError:
    _zstd = None

# The same codec rules as daemon/protocol.py (this file cannot import the daemon).
CODECS = ("zstd", "zlib")
ZSTD_LEVEL = 1
ZLIB_LEVEL = 1
MIN_SAVING = 1 / 16  # send compressed only when that saves at least this fraction
ZLIB_PROBE_BYTES = 64 * 1024  # zlib is slow on noise: try a sample from the middle first
COMPRESS_MODES = ("auto", "zstd", "zlib", "off")


# ---- errors: each says what to do ---------------------------------------------------------


class DaemonError(Exception):
    """The daemon answered with an error (code from PROTOCOL.md) or the exchange failed."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


def serve_command(endpoint: str) -> str:
    return f"dhi serve --bind {endpoint}"


class DaemonUnavailable(DaemonError):
    def __init__(self, endpoint: str, waited: float, why: str = "") -> None:
        detail = f" ({why})" if why else f" within {waited:g} s"
        super().__init__(
            "unavailable",
            f"No DHI daemon answered at {endpoint}{detail}. "
            f"Start it in a terminal with:\n\n    {serve_command(endpoint)}\n\n"
            "then run this filter again.",
        )
        self.endpoint = endpoint


class DaemonLost(DaemonError):
    def __init__(self, endpoint: str, why: str) -> None:
        super().__init__(
            "lost",
            f"The DHI daemon at {endpoint} went away mid-job ({why}); it may have been "
            f"stopped or restarted. Check it with `dhi ping --endpoint {endpoint}` "
            f"(start it with `{serve_command(endpoint)}`) and run this filter again.",
        )
        self.endpoint = endpoint


class KeyConfigError(DaemonError):
    """CURVE keys that are missing, unreadable or unusable; the message says how to fix it."""

    def __init__(self, message: str) -> None:
        super().__init__("config", message)


class HandshakeRefused(DaemonError):
    """A daemon answered but the CURVE handshake failed (key not authorised, wrong server
    key, or keys missing for a studio daemon). Not DaemonUnavailable: one is running."""

    def __init__(self, endpoint: str, message: str) -> None:
        super().__init__("handshake", message)
        self.endpoint = endpoint


class ReplyTimeout(DaemonError):
    def __init__(self, op: str, waited: float) -> None:
        super().__init__(
            "timeout",
            f'The DHI daemon did not finish "{op}" within {waited:g} s. It may be overloaded: '
            "try a smaller selection, or raise the timeout in the filter's dialog.",
        )


# ---- messages -----------------------------------------------------------------------------


@dataclass
class Buffer:
    name: str
    dtype: str  # "uint8" or "float32"
    shape: tuple[int, int, int]  # H, W, C
    data: bytes

    def __post_init__(self) -> None:
        if self.dtype not in ITEMSIZE:
            raise ValueError(f"buffer {self.name!r}: dtype must be uint8 or float32")
        if len(self.shape) != 3 or min(self.shape) < 1:
            raise ValueError(f"buffer {self.name!r}: shape must be [H, W, C], got {self.shape}")
        want = math.prod(self.shape) * ITEMSIZE[self.dtype]
        if len(self.data) != want:
            raise ValueError(
                f"buffer {self.name!r}: shape {list(self.shape)} {self.dtype} needs {want} "
                f"bytes, got {len(self.data)}"
            )

    @property
    def height(self) -> int:
        return self.shape[0]

    @property
    def width(self) -> int:
        return self.shape[1]

    @property
    def channels(self) -> int:
        return self.shape[2]

    def spec(self) -> dict[str, Any]:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}


@dataclass
class Progress:
    fraction: float
    stage: str


@dataclass
class Reply:
    id: str
    result: dict[str, Any]
    buffers: dict[str, Buffer] = field(default_factory=dict)


# ---- compressed buffers -------------------------------------------------------------------


def available_codecs() -> tuple[str, ...]:
    return tuple(c for c in CODECS if c != "zstd" or _zstd is not None)


def compress_data(codec: str, data: bytes) -> bytes | None:
    """`data` compressed with `codec`, or None when that would not pay (send it raw)."""
    n = len(data)
    if codec == "zlib" and n > 4 * ZLIB_PROBE_BYTES:
        start = (n - ZLIB_PROBE_BYTES) // 2
        probe = zlib.compress(data[start : start + ZLIB_PROBE_BYTES], ZLIB_LEVEL)
        if len(probe) > (1 - MIN_SAVING) * ZLIB_PROBE_BYTES:
            return None
    if codec == "zstd":
        out = _zstd.ZstdCompressor(level=ZSTD_LEVEL, write_checksum=True).compress(data)
    else:
        out = zlib.compress(data, ZLIB_LEVEL)
    return out if len(out) <= (1 - MIN_SAVING) * n else None


def decompress_data(codec: str, data: bytes, nbytes: int, name: str) -> bytes:
    """A reply buffer decoded into exactly `nbytes` bytes; the output never grows past that."""
    bad = f"the daemon's reply buffer {name!r} ({codec})"
    if codec not in available_codecs():
        raise DaemonError("bad_reply", f"{bad} uses a codec this plug-in cannot decode")
    try:
        if codec == "zstd":
            with _zstd.ZstdDecompressor().stream_reader(data, read_across_frames=True) as r:
                out = r.read(nbytes)
                extra = r.read(1) if len(out) == nbytes else b""
        else:
            d = zlib.decompressobj()
            out = d.decompress(data, nbytes)
            extra = d.decompress(d.unconsumed_tail, 1) if not d.eof else b""
    except (zlib.error, getattr(_zstd, "ZstdError", zlib.error)) as exc:
        raise DaemonError("bad_reply", f"{bad} is corrupt: {exc}") from None
    if extra or len(out) != nbytes:
        raise DaemonError("bad_reply", f"{bad} does not decode to its declared {nbytes} bytes")
    return out


def compress_mode(value: str | None) -> str:
    """The argument, else $DHI_COMPRESS, else `compress` in the client config, else auto."""
    if value is None:
        value = os.environ.get("DHI_COMPRESS")
    if value is None:
        cfg: dict[str, Any] = {}
        with contextlib.suppress(KeyConfigError):  # the keys' path reports a broken config
            cfg = read_client_config()
        value = cfg.get("compress", "auto")
    if value not in COMPRESS_MODES:
        raise KeyConfigError(
            f"compress is {value!r}; it must be one of {', '.join(COMPRESS_MODES)} "
            f"(the Client argument, $DHI_COMPRESS or {client_config_path()})"
        )
    if value == "zstd" and _zstd is None:
        raise KeyConfigError(
            "compress is zstd, but this Python has no zstandard package; install it for "
            "GIMP's Python or use compress = zlib (or auto)"
        )
    return value


def codec_for(mode: str, endpoint: str) -> str | None:
    """The codec for `endpoint`: auto compresses only for remote TCP (bandwidth matters
    there; on loopback and ipc, encoding costs more than copying)."""
    if mode == "off":
        return None
    if mode == "auto":
        remote = endpoint.startswith("tcp://") and not is_loopback(endpoint)
        return available_codecs()[0] if remote else None
    return mode


def build_request(
    rid: str,
    op: str,
    args: dict[str, Any],
    buffers: Sequence[Buffer],
    codec: str | None = None,
) -> list:
    """A request; with `codec`, uint8 buffers go compressed where that pays, and the
    daemon is asked (`accept`) to compress its results too."""
    specs, frames = [], []
    for b in buffers:
        spec = b.spec()
        data = compress_data(codec, b.data) if codec and b.dtype == "uint8" else None
        if data is not None:
            spec["codec"] = codec
        specs.append(spec)
        frames.append(data if data is not None else b.data)
    header: dict[str, Any] = {"dhi": PROTOCOL, "id": rid, "op": op, "args": args, "buffers": specs}
    if codec:
        header["accept"] = list(available_codecs())
    frame0 = json.dumps(header, allow_nan=False, separators=(",", ":")).encode("utf-8")
    return [frame0, *frames]


def parse_reply(frames: list[bytes]) -> tuple[dict[str, Any], dict[str, Buffer]]:
    try:
        header = json.loads(bytes(frames[0]).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise DaemonError(
            "bad_reply", f"the daemon sent a reply that is not JSON ({exc})"
        ) from None
    if not isinstance(header, dict):
        raise DaemonError("bad_reply", "the daemon sent a reply that is not a JSON object")
    specs = header.get("buffers") or []
    if len(specs) != len(frames) - 1:
        raise DaemonError(
            "bad_reply", f"the reply declares {len(specs)} buffers but carries {len(frames) - 1}"
        )
    buffers: dict[str, Buffer] = {}
    for spec, raw in zip(specs, frames[1:], strict=True):
        try:
            data = bytes(raw)
            codec = spec.get("codec")
            if codec is not None:
                nbytes = math.prod(spec["shape"]) * ITEMSIZE[spec["dtype"]]
                data = decompress_data(str(codec), data, nbytes, str(spec["name"]))
            buf = Buffer(str(spec["name"]), spec["dtype"], tuple(spec["shape"]), data)
        except (KeyError, TypeError, ValueError) as exc:
            raise DaemonError("bad_reply", f"a reply buffer is malformed: {exc}") from None
        buffers[buf.name] = buf
    return header, buffers


# ---- CURVE keys: the config the CLI and the Tk applet read (daemon/client.py) ---------------

KEY_LEN = 40  # a 32-byte Curve25519 key in Z85
KEYS_HOW = (
    "set DHI_SERVER_KEY (the daemon's server.key, from its admin) and DHI_CLIENT_KEY (your "
    "NAME.key_secret), or server_key/client_key in {config}; make your pair with "
    "`dhi keys new --out DIR --name NAME` and have the admin run `dhi keys authorise NAME.key` "
    "(docs/studio.md)"
)


@dataclass
class CurveKeys:
    server_public: bytes  # Z85
    public: bytes
    secret: bytes


def is_loopback(endpoint: str) -> bool:
    """ipc:// and TCP to a loopback address need no keys; anything else is remote."""
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    if not endpoint.startswith("tcp://"):
        return False
    host = endpoint[len("tcp://") :].rpartition(":")[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may be another machine


def client_config_path() -> str:
    return os.path.expanduser(
        os.environ.get("DHI_CLIENT_CONFIG") or os.path.join("~", ".config", "dhi", "client.toml")
    )


def read_client_config() -> dict[str, Any]:
    """The shared client config (TOML), {} when there is none."""
    path = client_config_path()
    if not os.path.isfile(path):
        return {}
    try:
        import tomllib
    except ImportError:  # Python < 3.11: environment variables only
        raise KeyConfigError(
            f"{path} cannot be read by this Python (no tomllib before 3.11); set "
            "DHI_SERVER_KEY and DHI_CLIENT_KEY in the environment instead"
        ) from None
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except (OSError, ValueError) as exc:
        raise KeyConfigError(f"client config {path} cannot be read: {exc}") from None
    return data if isinstance(data, dict) else {}


def configured_key_paths() -> tuple[str, str]:
    """(server_key, client_key) from the environment, else from the client config."""
    server = os.environ.get("DHI_SERVER_KEY", "")
    client = os.environ.get("DHI_CLIENT_KEY", "")
    if not (server and client):
        cfg = read_client_config()
        server = server or str(cfg.get("server_key") or "")
        client = client or str(cfg.get("client_key") or "")
    return server, client


def _read_certificate(path: str) -> tuple[bytes | None, bytes | None]:
    import zmq.auth

    path = os.path.expanduser(path)
    if not os.path.isfile(path):
        raise KeyConfigError(f"key file {path} does not exist (create a pair with `dhi keys new`)")
    try:
        return zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise KeyConfigError(f"key file {path} cannot be read: {exc}") from None


def _check_key(key: bytes | None, path: str, which: str) -> bytes:
    from zmq.utils import z85

    try:
        ok = key is not None and len(key) == KEY_LEN and len(z85.decode(key)) == 32
    except (ValueError, KeyError, IndexError, TypeError):
        ok = False
    if not ok:
        raise KeyConfigError(
            f"key file {path} is corrupt or not a DHI key file: its {which} key is not a "
            f"{KEY_LEN}-character Z85 Curve25519 key. Ask for a fresh copy, or create a new "
            "pair with `dhi keys new --out DIR --name NAME`."
        )
    assert key is not None
    return key


def load_curve_keys(server_key: str, client_key: str) -> tuple[CurveKeys, list[str]]:
    """Both keys, checked (needs pyzmq), and any warnings (a secret readable by others)."""
    import zmq

    raw = server_key.strip()
    if len(raw) == KEY_LEN and not os.path.exists(os.path.expanduser(raw)):
        server_public = _check_key(raw.encode("ascii", "replace"), "DHI_SERVER_KEY", "public")
    else:
        server_public = _check_key(_read_certificate(raw)[0], raw, "public")
    public, secret = _read_certificate(client_key)
    public = _check_key(public, client_key, "public")
    if secret is None:
        raise KeyConfigError(
            f"{client_key} holds only a public key; the client key must be your .key_secret "
            "file (made next to it by `dhi keys new`)"
        )
    secret = _check_key(secret, client_key, "secret")
    if zmq.curve_public(secret) != public:
        raise KeyConfigError(
            f"key file {client_key} is corrupt: its public and secret keys do not belong "
            "together. Create a new pair with `dhi keys new --out DIR --name NAME`."
        )
    warnings = []
    with contextlib.suppress(OSError):
        mode = stat.S_IMODE(os.stat(os.path.expanduser(client_key)).st_mode)
        if mode & 0o077:
            warnings.append(
                f"secret key {client_key} is readable by others (mode {mode:04o}); "
                f"run `chmod 600 {client_key}`"
            )
    return CurveKeys(server_public, public, secret), warnings


def zmtp_refusal(endpoint: str, reason: str) -> str:
    """Why the pure-Python transport cannot reach a CURVE daemon, and what to do."""
    return (
        f"{reason}, so the daemon there accepts only CURVE-encrypted connections. This "
        "plug-in is using its pure-Python ZMTP transport (GIMP's Python has no pyzmq, or "
        "DHI_TRANSPORT/transport is set to zmtp), and that transport cannot do CURVE: it "
        "has no crypto library, and DHI will not send your drawing unencrypted over the "
        "network. Fix: install pyzmq for the Python that GIMP runs (Debian/Ubuntu: `sudo "
        "apt install python3-zmq`; elsewhere `python3 -m pip install pyzmq` with GIMP's "
        "own Python) and set the transport to auto; or use a daemon on this machine "
        f"(`dhi serve`, tcp://127.0.0.1:5555) instead of {endpoint}."
    )


# ---- transports ---------------------------------------------------------------------------


class ZmtpTransport:
    name = "zmtp"

    def __init__(self, endpoint: str, connect_timeout: float) -> None:
        self._sock = zmtp.ZmtpDealer(endpoint, timeout=connect_timeout)

    def send(self, frames: list[bytes]) -> None:
        self._sock.send(frames)

    def recv(self, timeout: float) -> list[bytes] | None:
        return self._sock.recv(timeout)

    def silent_for(self) -> float:
        return time.monotonic() - self._sock.last_heard

    def close(self) -> None:
        self._sock.close()


class PyzmqTransport:
    """libzmq's DEALER; a socket monitor turns a dropped connection into ConnectionLost and
    a failed CURVE handshake into HandshakeRefused, saying which key is wrong."""

    name = "pyzmq"

    def __init__(
        self, endpoint: str, connect_timeout: float, keys: CurveKeys | None = None
    ) -> None:
        import zmq

        self._zmq = zmq
        self._ctx = zmq.Context.instance()
        sock = self._ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.IMMEDIATE, 1)  # don't queue requests for a daemon that isn't there
        sock.setsockopt(zmq.HEARTBEAT_IVL, 2000)
        sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, 6000)
        if keys is not None:  # CurveZMQ: libzmq encrypts and authenticates every frame
            sock.curve_serverkey = keys.server_public
            sock.curve_publickey = keys.public
            sock.curve_secretkey = keys.secret
        self._auth_failed = getattr(zmq, "EVENT_HANDSHAKE_FAILED_AUTH", 0)
        self._proto_failed = getattr(zmq, "EVENT_HANDSHAKE_FAILED_PROTOCOL", 0) | getattr(
            zmq, "EVENT_HANDSHAKE_FAILED_NO_DETAIL", 0
        )
        events = zmq.EVENT_CONNECTED | zmq.EVENT_DISCONNECTED
        self._monitor = sock.get_monitor_socket(events | self._auth_failed | self._proto_failed)
        sock.connect(endpoint)
        self._sock = sock
        self._endpoint = endpoint
        self._curve = keys is not None
        self._connect_timeout = connect_timeout
        self._connected = False
        self._lost = ""
        self._refused = ""
        self._last = time.monotonic()

    def _refusal(self, event: int) -> str:
        where = f"the DHI daemon at {self._endpoint}"
        if event & self._auth_failed:
            return (
                f"{where} refused this client's key at the CURVE handshake: it is not "
                "authorised there. Send your public key (NAME.key) to the daemon's admin, "
                "who runs `dhi keys authorise NAME.key`."
            )
        if not self._curve:
            return f"{where} requires CURVE keys (a studio daemon); " + KEYS_HOW.format(
                config=client_config_path()
            )
        return (
            f"the CURVE handshake with {where} failed: the server key this plug-in uses is "
            "probably not that daemon's (get its current server.key from the admin)."
        )

    def _check_monitor(self) -> None:
        from zmq.utils.monitor import recv_monitor_message

        zmq = self._zmq
        while self._monitor.poll(0):
            event = recv_monitor_message(self._monitor)["event"]
            if event == zmq.EVENT_CONNECTED:
                self._connected = True
            elif event == zmq.EVENT_DISCONNECTED and self._connected:
                self._lost = "the connection closed"
            elif event & (self._auth_failed | self._proto_failed) and not self._refused:
                self._refused = self._refusal(event)
        if self._refused:  # a refused handshake also closes the connection: say why
            raise HandshakeRefused(self._endpoint, self._refused)
        if self._lost:
            raise zmtp.ConnectionLost(self._lost)

    def send(self, frames: list[bytes]) -> None:
        zmq = self._zmq
        deadline = time.monotonic() + self._connect_timeout
        while True:  # with IMMEDIATE, a send waits until a connection exists
            self._check_monitor()
            try:
                self._sock.send_multipart(frames, flags=zmq.NOBLOCK, copy=False)
                return
            except zmq.Again:
                if time.monotonic() > deadline:
                    raise ConnectionRefusedError("nothing is listening there") from None
                time.sleep(0.01)

    def recv(self, timeout: float) -> list[bytes] | None:
        deadline = time.monotonic() + timeout
        while True:
            self._check_monitor()
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            if self._sock.poll(int(min(left, 0.25) * 1000) + 1):
                self._last = time.monotonic()
                return self._sock.recv_multipart()

    def silent_for(self) -> float:
        return 0.0  # libzmq's own heartbeat (HEARTBEAT_TIMEOUT) finds a dead daemon

    def close(self) -> None:
        self._sock.close(linger=0)
        self._monitor.close(linger=0)


def pyzmq_available() -> bool:
    try:
        import zmq  # noqa: F401
    except Exception:  # noqa: BLE001 - any import failure means "use ZMTP"
        return False
    return True


def transport_kind(kind: str) -> str:
    if kind == "auto":
        return "pyzmq" if pyzmq_available() else "zmtp"
    if kind not in ("pyzmq", "zmtp"):
        raise ValueError(f"transport must be auto, pyzmq or zmtp, not {kind!r}")
    return kind


def make_transport(kind: str, endpoint: str, connect_timeout: float, keys: CurveKeys | None = None):
    kind = transport_kind(kind)
    if kind == "pyzmq":
        return PyzmqTransport(endpoint, connect_timeout, keys)
    if keys is not None:  # Client.connect refuses this first, with the reason and the fix
        raise KeyConfigError(zmtp_refusal(endpoint, "CURVE keys were given"))
    return ZmtpTransport(endpoint, connect_timeout)


# ---- the client ---------------------------------------------------------------------------


class Client:
    """One connection to the daemon. Not thread-safe: one caller at a time."""

    def __init__(
        self,
        endpoint: str = DEFAULT_ENDPOINT,
        transport: str = "auto",
        connect_timeout: float = 5.0,
        timeout: float = 300.0,
        liveness: float = 12.0,
        server_key: str | None = None,
        client_key: str | None = None,
        compress: str | None = None,
    ) -> None:
        zmtp.parse_endpoint(endpoint)  # a malformed endpoint fails here, clearly
        transport_kind(transport)  # so does an unknown transport name
        self.endpoint = endpoint
        self.codec = codec_for(compress_mode(compress), endpoint)
        self.transport_kind = transport
        # Keys given here are used for any endpoint; the config's only for remote ones.
        self._key_args = (server_key or "", client_key or "")
        self.key_warnings: list[str] = []
        self.connect_timeout = connect_timeout
        self.timeout = timeout
        self.liveness = liveness
        self._t: Any = None
        self._inbox: dict[str, deque[list[bytes]]] = defaultdict(deque)
        self.server: dict[str, Any] = {}  # the daemon's ping answer
        self._ops: set[str] | None = None
        self.limits: dict[str, Any] = {}

    @property
    def transport(self) -> str:
        return self._t.name if self._t is not None else self.transport_kind

    # ---- connection ---------------------------------------------------------------------

    def connect(self) -> dict[str, Any]:
        """Connect and ping; DaemonUnavailable (naming `dhi serve`) if nothing answers."""
        if self._t is not None:
            return self.server
        t0 = time.monotonic()
        keys = self._curve_keys()
        try:
            self._t = make_transport(self.transport_kind, self.endpoint, self.connect_timeout, keys)
        except (OSError, zmtp.HandshakeError) as exc:
            raise DaemonUnavailable(self.endpoint, self.connect_timeout, _why(exc)) from None
        try:
            left = max(0.5, self.connect_timeout - (time.monotonic() - t0))
            self.server = self._call_once("ping", {}, (), left, None, connecting=True).result
        except DaemonError:
            self.close()
            raise
        if self.server.get("protocol") != PROTOCOL:
            self.close()
            raise DaemonError(
                "protocol",
                f"the daemon at {self.endpoint} speaks protocol {self.server.get('protocol')}, "
                f"this plug-in speaks {PROTOCOL}; reinstall the plug-in with "
                "`dhi install-gimp-plugin` from the same DHI checkout as the daemon",
            )
        return self.server

    def _curve_keys(self) -> CurveKeys | None:
        """The keys this connection needs, or None (loopback, no keys given); KeyConfigError
        when a remote endpoint has none, or the ZMTP fallback would have to do CURVE."""
        server_key, client_key = self._key_args
        explicit = bool(server_key or client_key)
        remote = not is_loopback(self.endpoint)
        if not explicit and not remote:
            return None
        kind = transport_kind(self.transport_kind)
        if kind == "zmtp":
            reason = (
                f"{self.endpoint} is not a loopback address"
                if remote
                else "CURVE keys were given for this daemon"
            )
            raise KeyConfigError(zmtp_refusal(self.endpoint, reason))
        where = "the Client arguments"
        if not explicit:
            server_key, client_key = configured_key_paths()
            where = f"DHI_SERVER_KEY/DHI_CLIENT_KEY or {client_config_path()}"
            if not server_key and not client_key:
                raise KeyConfigError(
                    f"{self.endpoint} is not a loopback address, so the daemon there requires "
                    "CURVE: " + KEYS_HOW.format(config=client_config_path())
                )
        if not server_key or not client_key:
            missing = "server_key (the daemon's server.key)" if not server_key else "client_key"
            raise KeyConfigError(
                f"CURVE needs both the daemon's public key and your key pair; {missing} is "
                f"not set ({where}). Make a pair with `dhi keys new --out DIR --name NAME`."
            )
        keys, self.key_warnings = load_curve_keys(server_key, client_key)
        for warning in self.key_warnings:
            print(f"DHI: warning: {warning}", file=sys.stderr)
        return keys

    def close(self) -> None:
        if self._t is not None:
            try:
                self._t.close()
            finally:
                self._t = None
        self._inbox.clear()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- requests -----------------------------------------------------------------------

    def send(
        self, op: str, args: dict[str, Any] | None = None, buffers: Sequence[Buffer] = ()
    ) -> str:
        """Send a request and return its id; `wait(rid)` collects the reply."""
        if self._t is None:
            self.connect()
        rid = uuid.uuid4().hex
        frames = build_request(rid, op, dict(args or {}), buffers, self.codec)
        try:
            self._t.send(frames)
        except (OSError, zmtp.ConnectionLost) as exc:
            self.close()
            raise DaemonLost(self.endpoint, _why(exc)) from None
        return rid

    def wait(
        self,
        rid: str,
        op: str,
        timeout: float | None = None,
        on_progress: Callable[[Progress], None] | None = None,
        connecting: bool = False,
    ) -> Reply:
        timeout = self.timeout if timeout is None else timeout
        deadline = time.monotonic() + timeout
        while True:
            frames = self._next(rid, deadline, op, timeout, connecting)
            header, buffers = parse_reply(frames)
            event = header.get("event")
            if event == "progress":
                if on_progress is not None:
                    on_progress(
                        Progress(float(header.get("fraction", 0.0)), str(header.get("stage", "")))
                    )
                continue
            self._inbox.pop(rid, None)
            if event == "error":
                err = header.get("error") or {}
                raise DaemonError(str(err.get("code", "internal")), str(err.get("message", "")))
            if event != "result":
                raise DaemonError("bad_reply", f"unexpected event {event!r} from the daemon")
            return Reply(rid, header.get("result") or {}, buffers)

    def _next(
        self, rid: str, deadline: float, op: str, timeout: float, connecting: bool
    ) -> list[bytes]:
        if self._inbox[rid]:
            return self._inbox[rid].popleft()
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                self._inbox.pop(rid, None)
                if connecting:
                    self.close()
                    raise DaemonUnavailable(
                        self.endpoint, timeout, f"no answer to ping within {timeout:g} s"
                    )
                # Don't leave the daemon working for nobody: cancel, best effort.
                with contextlib.suppress(OSError, zmtp.ConnectionLost):
                    self._t.send(build_request(uuid.uuid4().hex, "cancel", {"target": rid}, ()))
                raise ReplyTimeout(op, timeout)
            try:
                frames = self._t.recv(min(left, 1.0))
            except zmtp.ConnectionLost as exc:
                self.close()
                if connecting:
                    raise DaemonUnavailable(self.endpoint, timeout, _why(exc)) from None
                raise DaemonLost(self.endpoint, _why(exc)) from None
            if frames is None:
                if self._t.silent_for() > self.liveness:
                    self.close()
                    raise DaemonLost(
                        self.endpoint, f"no heartbeat for {self.liveness:g} s"
                    ) from None
                continue
            try:
                got = json.loads(bytes(frames[0])).get("id")
            except (ValueError, AttributeError):
                got = None
            if got == rid:
                return frames
            if got is not None:
                self._inbox[got].append(frames)

    def _call_once(
        self,
        op: str,
        args: dict[str, Any],
        buffers: Sequence[Buffer],
        timeout: float | None,
        on_progress: Callable[[Progress], None] | None,
        connecting: bool = False,
    ) -> Reply:
        rid = uuid.uuid4().hex
        try:
            self._t.send(build_request(rid, op, args, buffers, self.codec))
        except (OSError, zmtp.ConnectionLost) as exc:
            self.close()
            if connecting:
                raise DaemonUnavailable(self.endpoint, self.connect_timeout, _why(exc)) from None
            raise DaemonLost(self.endpoint, _why(exc)) from None
        return self.wait(rid, op, timeout, on_progress, connecting)

    def call(
        self,
        op: str,
        args: dict[str, Any] | None = None,
        buffers: Sequence[Buffer] = (),
        timeout: float | None = None,
        on_progress: Callable[[Progress], None] | None = None,
    ) -> Reply:
        """Run one operation to its end; progress events go to `on_progress`."""
        self.connect()
        return self._call_once(op, dict(args or {}), buffers, timeout, on_progress)

    # ---- conveniences -------------------------------------------------------------------

    def operations(self) -> set[str]:
        """Names of the daemon's operations (asked once per connection)."""
        if self._ops is None:
            info = self.call("info", timeout=self.connect_timeout).result
            self._ops = {o["name"] for o in info.get("operations", [])}
            self.limits = info.get("limits", {})
        return self._ops

    def has(self, op: str) -> bool:
        return op in self.operations()

    def max_pixels(self, default: int = 64 * 1024 * 1024) -> int:
        self.operations()
        return int(self.limits.get("max_pixels", default))


def _why(exc: BaseException) -> str:
    if isinstance(exc, ConnectionRefusedError):
        return "connection refused: nothing is listening there"
    if isinstance(exc, TimeoutError):
        return "the connection attempt timed out"
    return str(exc) or type(exc).__name__


# ---- finding the daemon: the config that `dhi install-gimp-plugin` writes --------------------

CONFIG_NAME = "dhi-config.json"


def load_config(folder: str) -> dict[str, Any]:
    """The installer's config next to the plug-in; {} when absent or unreadable."""
    import os

    path = os.path.join(folder, CONFIG_NAME)
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def resolve_endpoint(argument: str, config: dict[str, Any]) -> str:
    """The filter's argument, else $DHI_ENDPOINT, else the installer's config, else the default."""
    import os

    for candidate in (argument, os.environ.get("DHI_ENDPOINT", ""), config.get("endpoint", "")):
        if isinstance(candidate, str) and candidate.strip():
            return candidate.strip()
    return DEFAULT_ENDPOINT


def daemon_command(config: dict[str, Any], endpoint: str) -> list[str] | None:
    """How to start the configured install's daemon, or None if no usable install is named."""
    import os

    exe = config.get("dhi_executable", "")
    if isinstance(exe, str) and exe and os.path.isfile(exe) and os.access(exe, os.X_OK):
        return [exe, "serve", "--bind", endpoint]
    return None


def start_daemon(
    config: dict[str, Any],
    endpoint: str,
    log_path: str,
    wait: float = 60.0,
    on_wait: Callable[[float], None] | None = None,
) -> dict[str, Any]:
    """Start the configured daemon detached (it outlives GIMP) and wait until it answers.

    Returns its ping answer plus its "pid"; raises DaemonUnavailable with the log's tail if it does not
    come up within `wait` seconds (loading the models takes a few).
    """
    import os
    import subprocess

    cmd = daemon_command(config, endpoint)
    if cmd is None:
        raise DaemonUnavailable(endpoint, 0, "no DHI install is configured to start")
    os.makedirs(os.path.dirname(log_path) or ".", exist_ok=True)
    log = open(log_path, "ab")  # noqa: SIM115 - handed to the child
    kwargs: dict[str, Any] = {}
    if os.name == "nt":
        kwargs["creationflags"] = 0x00000008 | 0x00000200  # DETACHED_PROCESS | NEW_GROUP
    else:
        kwargs["start_new_session"] = True  # not killed with the plug-in or GIMP
    proc = subprocess.Popen(
        cmd,
        stdin=subprocess.DEVNULL,
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=config.get("install_dir") or None,
        **kwargs,
    )
    log.close()
    t0 = time.monotonic()
    while time.monotonic() - t0 < wait:
        if proc.poll() is not None:
            break
        if on_wait is not None:
            on_wait(time.monotonic() - t0)
        try:
            # A remote (CURVE) endpoint needs pyzmq and the configured keys to be probed.
            kind = "zmtp" if is_loopback(endpoint) else "auto"
            with Client(endpoint, transport=kind, connect_timeout=1.0) as probe:
                return {**probe.connect(), "pid": proc.pid}
        except DaemonError:
            time.sleep(0.5)
    tail = ""
    try:
        with open(log_path, "rb") as fh:
            tail = fh.read()[-600:].decode("utf-8", "replace").strip()
    except OSError:
        pass
    why = (
        f"it exited with code {proc.returncode}" if proc.poll() is not None else "it did not answer"
    )
    raise DaemonUnavailable(endpoint, wait, f"started `{' '.join(cmd)}` but {why}; log: {tail}")
