"""Which client identity is behind each connection, so that a disconnect cancels its jobs.

ROUTER_NOTIFY is a draft API missing from pyzmq's wheels, so the daemon learns of
connections and disconnects through the socket monitor, whose events name only the
connection's file descriptor; each request's frames carry the same descriptor (SRCFD).
Two races make the naive fd -> identity map wrong:

- **A request read after its connection closed.** A client that sends and closes at once
  leaves its request in the socket's queue while the monitor already reports the close.
  That client is gone: its request must not run for nobody (CI caught this one).
- **fd reuse.** The OS hands a new connection the number of one that just closed, so a
  request on fd 7 may belong to the old connection or to the new one.

Both are settled by order. libzmq emits ACCEPTED before a connection's first message and
DISCONNECTED before its fd is closed (so before the fd can be reused), on one monitor
stream. Provided the monitor is read after each request (`Server._drain_requests` does),
every event that precedes a request has been applied when the request is looked up. What
order alone cannot settle is which of two connections on one fd a new identity belongs
to, when the older one closed without having been heard from: there libzmq's own
routing ids (a counter, 0x00 + 4 bytes, given in connection order) decide, and a client
that chose its own id is kept alive rather than risk cancelling live work.
"""

from __future__ import annotations

from collections import Counter, OrderedDict
from dataclasses import dataclass

# Identities that left, remembered so that their late requests are dropped, not run.
GONE_MEMORY = 4096
# Closed-but-never-heard-from connections remembered per fd (their requests may trail).
MAX_SILENT = 8


@dataclass
class _Conn:
    fd: int
    open: bool = True
    identity: bytes | None = None


def _counter(identity: bytes) -> int | None:
    """libzmq's generated routing id, as its sequence number; None for a chosen id."""
    if len(identity) == 5 and identity[0] == 0:
        return int.from_bytes(identity[1:], "big")
    return None


class PeerTable:
    """Connections by fd, in the monitor's order, and the identity heard on each."""

    def __init__(self) -> None:
        self._current: dict[int, _Conn] = {}  # fd -> the latest connection accepted on it
        self._silent: Counter[int] = Counter()  # fd -> closed connections never heard from
        self._conn_of: dict[bytes, _Conn] = {}
        self._gone: OrderedDict[bytes, None] = OrderedDict()

    # ---- monitor events ----------------------------------------------------------------

    def accepted(self, fd: int) -> bytes | None:
        """A connection arrived on `fd`. Returns an identity known gone, if any: a
        connection still open on that fd must have closed unreported."""
        gone = self._close(fd)
        self._current[fd] = _Conn(fd)
        return gone

    def disconnected(self, fd: int) -> bytes | None:
        """The monitor reported `fd` closed: the identity that is gone, or None."""
        return self._close(fd)

    def _close(self, fd: int) -> bytes | None:
        conn = self._current.get(fd)
        if conn is None or not conn.open:
            return None
        conn.open = False
        if conn.identity is None:  # a request of its may still be queued
            self._silent[fd] = min(MAX_SILENT, self._silent[fd] + 1)
            return None
        if self._conn_of.get(conn.identity) is not conn:
            return None  # a chosen id that has moved to a newer connection: still here
        self._leave(conn.identity)
        return conn.identity

    # ---- requests ----------------------------------------------------------------------

    def seen(self, fd: int, identity: bytes) -> list[bytes]:
        """Record a request from `identity` on `fd`.

        Returns the identities now known to be gone. `identity` itself is among them when
        its connection has already closed: the caller drops the request.
        """
        conn = self._conn_of.get(identity)
        if conn is not None and conn.fd == fd:
            return []
        cur = self._current.get(fd)
        if cur is None:  # its ACCEPTED event was lost (monitor queue overflow): assume open
            cur = self._current[fd] = _Conn(fd)
        if identity in self._gone and (_counter(identity) is not None or not self._free(cur)):
            return [identity]  # a request that trailed its own disconnect
        if conn is not None:  # a chosen id that reconnected on another fd (the old one's
            del self._conn_of[identity]  # close, when it comes, must not take it away)
        if self._free(cur):
            self._bind(cur, identity)
            return []
        if not cur.open:  # every connection on this fd has closed: this one's too
            return self._trailing(fd, identity)
        # The open connection is another identity's: one of the two belongs to an older,
        # closed connection on this fd. The later routing id is the later connection.
        other = cur.identity
        assert other is not None
        mine, theirs = _counter(identity), _counter(other)
        if mine is not None and theirs is not None and mine > theirs:
            self._leave(other)
            self._bind(cur, identity)
            return [other]
        if mine is not None and theirs is not None:
            return self._trailing(fd, identity)
        return []  # chosen ids: cannot tell, so cancel nobody (the request runs)

    def _free(self, conn: _Conn) -> bool:
        return conn.open and conn.identity is None

    def _bind(self, conn: _Conn, identity: bytes) -> None:
        conn.identity = identity
        self._conn_of[identity] = conn
        self._gone.pop(identity, None)

    def _trailing(self, fd: int, identity: bytes) -> list[bytes]:
        """`identity` spoke on a connection of `fd` that has closed."""
        if self._silent[fd] > 0:
            self._silent[fd] -= 1
            if not self._silent[fd]:
                del self._silent[fd]
        self._remember_gone(identity)
        return [identity]

    def _leave(self, identity: bytes) -> None:
        self._conn_of.pop(identity, None)
        self._remember_gone(identity)

    def _remember_gone(self, identity: bytes) -> None:
        self._gone[identity] = None
        self._gone.move_to_end(identity)
        while len(self._gone) > GONE_MEMORY:
            self._gone.popitem(last=False)

    def __len__(self) -> int:
        """Connections open and heard from."""
        return len(self._conn_of)
