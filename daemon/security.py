"""Studio mode security: CurveZMQ keys, the authorised-clients folder and ZAP authentication.

No home-made crypto: key pairs come from `zmq.curve_keypair`, the files use ZeroMQ's own
certificate format (`zmq.auth`), and the handshake is CurveZMQ, checked by a ZAP handler
(`zmq.auth.thread.ThreadAuthenticator`) against the public keys in the authorised folder.

Policy (enforced by the server, see `server_security`):
- loopback TCP and `ipc://` binds are open (NULL security) unless a key folder is given;
- any other bind needs `CURVE_DIR/server.key_secret` and `CURVE_DIR/authorised_clients/`,
  and the daemon refuses to start without them, naming the command that creates them.

Key folder layout (`dhi keys new --out DIR`, `dhi keys authorise CLIENT.key`):
    DIR/server.key              the server's public key: give it to every client
    DIR/server.key_secret       public + secret key, mode 0600: never leaves the server
    DIR/authorised_clients/*.key one public key per client allowed in
"""

from __future__ import annotations

import ipaddress
import logging
import os
import shutil
import stat
import threading
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator
from zmq.utils import z85

log = logging.getLogger("dhi.security")

SERVER_NAME = "server"
AUTHORISED = "authorised_clients"
KEY_LEN = 40  # a 32-byte Curve25519 key in Z85
ZAP_DOMAIN = "dhi"


def default_curve_dir() -> Path:
    return Path(os.environ.get("DHI_CURVE_DIR", "~/.config/dhi/curve")).expanduser()


class KeyFileError(Exception):
    """A key file that is missing, unreadable, malformed or inconsistent."""


class CurveRequired(Exception):
    """A non-loopback bind without the keys it needs; the message says how to create them."""


# ---- endpoints -----------------------------------------------------------------------------


def endpoint_host(endpoint: str) -> str | None:
    """The host part of a tcp:// endpoint, None for other transports."""
    if not endpoint.startswith("tcp://"):
        return None
    rest = endpoint[len("tcp://") :]
    if rest.startswith("["):  # tcp://[::1]:5555
        return rest[1:].split("]", 1)[0]
    return rest.rsplit(":", 1)[0]


def is_loopback(endpoint: str) -> bool:
    """True for ipc://, inproc:// and TCP on a loopback address (where no keys are needed)."""
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    host = endpoint_host(endpoint)
    if host is None:
        return False
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a hostname, an interface name or `*`: reachable from outside


# ---- key files -----------------------------------------------------------------------------


def _check_key_text(key: bytes | None, path: Path, which: str) -> bytes:
    if not key:
        raise KeyFileError(f"key file {path} has no {which} key; it is not a DHI/ZeroMQ key file")
    try:
        ok = len(key) == KEY_LEN and len(z85.decode(key)) == 32
    except (ValueError, KeyError, IndexError, TypeError):
        ok = False
    if not ok:
        raise KeyFileError(
            f"key file {path} is corrupt: its {which} key is not a {KEY_LEN}-character Z85 "
            "Curve25519 key (the file was edited or truncated). Ask for a fresh copy, or "
            "create a new pair with `dhi keys new --out DIR`."
        )
    return key


def _read(path: Path) -> tuple[bytes | None, bytes | None]:
    path = Path(path)
    if not path.is_file():
        raise KeyFileError(f"key file {path} does not exist (create one with `dhi keys new`)")
    try:
        return zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise KeyFileError(f"key file {path} cannot be read: {exc}") from None


def permission_warning(path: Path) -> str | None:
    """A warning when a secret key file can be read or written by anyone but its owner."""
    try:
        mode = stat.S_IMODE(Path(path).stat().st_mode)
    except OSError:
        return None
    if mode & 0o077:
        return (
            f"secret key {path} is readable by others (mode {mode:04o}); "
            f"run `chmod 600 {path}` so that only you can read it"
        )
    return None


def load_public(path: Path) -> bytes:
    """The Z85 public key from a `.key` (or `.key_secret`) file."""
    public, _ = _read(path)
    return _check_key_text(public, Path(path), "public")


def load_secret(path: Path) -> tuple[bytes, bytes]:
    """(public, secret) from a `.key_secret` file, checked for consistency and permissions."""
    path = Path(path)
    public, secret = _read(path)
    public = _check_key_text(public, path, "public")
    if secret is None:
        raise KeyFileError(
            f"key file {path} holds only a public key; give the matching .key_secret file "
            "(made next to it by `dhi keys new`)"
        )
    secret = _check_key_text(secret, path, "secret")
    if zmq.curve_public(secret) != public:
        raise KeyFileError(
            f"key file {path} is corrupt: its public and secret keys do not belong together "
            "(the file was edited). Create a new pair with `dhi keys new --out DIR`."
        )
    warning = permission_warning(path)
    if warning:
        log.warning(warning)
    return public, secret


def new_keypair(out: Path, name: str, force: bool = False) -> tuple[Path, Path]:
    """Write `out/name.key` and `out/name.key_secret` (mode 0600); refuses to overwrite."""
    out = Path(out).expanduser()
    public_path, secret_path = out / f"{name}.key", out / f"{name}.key_secret"
    if not force and (public_path.exists() or secret_path.exists()):
        raise KeyFileError(
            f"{public_path} already exists; pick another --name or pass --force to replace it "
            "(every client that holds the old public key then needs the new one)"
        )
    out.mkdir(parents=True, exist_ok=True)
    old_umask = os.umask(0o077)  # the secret file must never exist world-readable
    try:
        pub, sec = zmq.auth.create_certificates(out, name)
    finally:
        os.umask(old_umask)
    os.chmod(sec, 0o600)
    os.chmod(pub, 0o644)
    return Path(pub), Path(sec)


def authorise(client_key: Path, curve_dir: Path) -> Path:
    """Copy a client's public key into `curve_dir/authorised_clients/` and return its path."""
    client_key = Path(client_key)
    public = load_public(client_key)
    _, secret = _read(client_key)
    if secret is not None:
        raise KeyFileError(
            f"{client_key} holds a secret key; authorise the public half ({client_key.stem}.key) "
            "and keep the secret one on the client's machine"
        )
    folder = Path(curve_dir).expanduser() / AUTHORISED
    folder.mkdir(parents=True, exist_ok=True)
    for existing in folder.glob("*.key"):
        try:
            if load_public(existing) == public:
                return existing
        except KeyFileError:
            continue
    target = folder / client_key.name
    if target.exists():
        raise KeyFileError(
            f"{target} already holds a different key; rename {client_key} (e.g. alice-laptop.key)"
        )
    shutil.copyfile(client_key, target)
    os.chmod(target, 0o644)
    return target


def authorised_keys(folder: Path) -> set[bytes]:
    """Every valid public key in the folder; broken files are logged and skipped."""
    keys: set[bytes] = set()
    for path in sorted(Path(folder).glob("*.key")):
        try:
            keys.add(load_public(path))
        except KeyFileError as exc:
            log.warning("authorised key skipped", extra={"why": str(exc)})
    return keys


# ---- the server side -----------------------------------------------------------------------


@dataclass
class ServerKeys:
    public: bytes
    secret: bytes
    authorised: Path


def server_keys(curve_dir: Path, endpoint: str) -> ServerKeys:
    """The server's key pair and authorised folder, or CurveRequired saying how to make them."""
    curve_dir = Path(curve_dir).expanduser()
    secret_path = curve_dir / f"{SERVER_NAME}.key_secret"
    folder = curve_dir / AUTHORISED
    how = (
        f"Create them with `dhi keys new --out {curve_dir} --name {SERVER_NAME}`, then authorise "
        f"each artist's public key with `dhi keys authorise CLIENT.key --curve-dir {curve_dir}`"
    )
    if not secret_path.is_file():
        raise CurveRequired(
            f"binding {endpoint} (not loopback) needs CURVE keys, but {secret_path} is missing. "
            f"{how}. (Loopback and ipc:// binds need no keys.)"
        )
    if not folder.is_dir():
        raise CurveRequired(
            f"binding {endpoint} needs an authorised-clients folder, but {folder} is missing. "
            f"{how}."
        )
    public, secret = load_secret(secret_path)
    return ServerKeys(public, secret, folder)


class StudioAuthenticator(ThreadAuthenticator):
    """ZAP handler: CURVE keys from the authorised folder (re-read when it changes), and a
    log line with the peer's address for every rejected handshake."""

    def __init__(self, context: zmq.Context, folder: Path) -> None:
        super().__init__(context, log=logging.getLogger("dhi.zap"))
        self.folder = Path(folder)
        self._keys: set[bytes] = set()
        self._stamp: tuple[float, int] | None = None
        self._peer = ("", "")
        self._peer_key = ""
        self._lock = threading.Lock()
        self.rejected = 0

    def _current_keys(self) -> set[bytes]:
        try:
            st = self.folder.stat()
            stamp = (st.st_mtime, len(list(self.folder.glob("*.key"))))
        except OSError:
            stamp = None
        with self._lock:
            if stamp != self._stamp:  # `dhi keys authorise` takes effect without a restart
                self._keys = authorised_keys(self.folder) if stamp else set()
                self._stamp = stamp
                log.info("authorised clients loaded", extra={"clients": len(self._keys)})
            return self._keys

    def start_curve(self) -> None:
        self.start()
        self.configure_curve_callback(domain=ZAP_DOMAIN, credentials_provider=self)

    def callback(self, domain: str, key: bytes) -> bool:  # the credentials provider API
        return key in self._current_keys()

    async def handle_zap_message(self, msg: list[bytes]) -> None:
        if len(msg) >= 6:
            self._peer = (msg[3].decode("utf-8", "replace"), msg[5].decode("ascii", "replace"))
            key = msg[6] if len(msg) > 6 and len(msg[6]) == 32 else b""
            self._peer_key = z85.encode(key).decode() if key else ""
        await super().handle_zap_message(msg)

    def _send_zap_reply(
        self, request_id: bytes, status_code: bytes, status_text: bytes, user_id: str = "anonymous"
    ) -> None:
        if status_code != b"200":
            self.rejected += 1
            address, mechanism = self._peer
            log.warning(
                "rejected peer",
                extra={
                    "peer": address,
                    "mechanism": mechanism,
                    "client_key": self._peer_key,
                    "why": status_text.decode("utf-8", "replace"),
                },
            )
        super()._send_zap_reply(request_id, status_code, status_text, user_id)


def secure_server_socket(sock: zmq.Socket, keys: ServerKeys) -> None:
    sock.curve_secretkey = keys.secret
    sock.curve_publickey = keys.public
    sock.curve_server = True
    sock.zap_domain = ZAP_DOMAIN.encode()


def secure_client_socket(sock: zmq.Socket, server_public: bytes, public: bytes, secret: bytes):
    sock.curve_serverkey = server_public
    sock.curve_publickey = public
    sock.curve_secretkey = secret
