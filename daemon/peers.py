"""Which client identity is behind each connection, so that a disconnect cancels its jobs.

ROUTER_NOTIFY is a draft API missing from pyzmq's wheels, so the daemon learns of
disconnects through the socket monitor, whose events name only the connection's file
descriptor. File descriptors are reused: a client that closes and a new one that connects
straight away can get the same number, and the new client's first request can reach the
socket loop before the old client's disconnect event does. Taken naively, that late event
would cancel the new client's job. This table keeps the two apart.
"""

from __future__ import annotations

from collections import Counter


class PeerTable:
    """Connection fd -> client identity, robust to fd reuse."""

    def __init__(self) -> None:
        self._by_fd: dict[int, bytes] = {}
        # Disconnect events still to come for connections already known to be closed.
        self._stale: Counter[int] = Counter()

    def seen(self, fd: int, identity: bytes) -> bytes | None:
        """Record a request from `identity` on `fd`.

        Returns the identity that held `fd` before, if it was another one: that client's
        connection has closed (two open connections never share an fd), though its
        disconnect event has not been read yet. The caller treats it as gone now.
        """
        previous = self._by_fd.get(fd)
        self._by_fd[fd] = identity
        if previous is None or previous == identity:
            return None
        self._stale[fd] += 1  # its event is on its way: it must not hit the new client
        return previous

    def disconnected(self, fd: int) -> bytes | None:
        """The monitor reported `fd` closed: the identity that is gone, or None."""
        if self._stale[fd] > 0:
            self._stale[fd] -= 1
            if not self._stale[fd]:
                del self._stale[fd]
            return None
        return self._by_fd.pop(fd, None)

    def __len__(self) -> int:
        return len(self._by_fd)
