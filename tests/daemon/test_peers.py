"""Disconnects cancel the right client's jobs: when the OS reuses a closed fd, and when a
request is read only after its client has gone."""

from __future__ import annotations

import json
import time

import numpy as np
import zmq

from daemon.client import Client
from daemon.peers import PeerTable
from daemon.protocol import build_request


def zid(n: int) -> bytes:
    """A routing id as libzmq generates them: 0x00 and a connection counter."""
    return b"\x00" + n.to_bytes(4, "big")


def test_a_disconnect_names_the_client_on_that_fd():
    t = PeerTable()
    assert t.accepted(7) is None
    assert t.seen(7, zid(1)) == []
    assert t.seen(7, zid(1)) == []  # more requests on the same connection
    assert t.disconnected(7) == zid(1)
    assert t.disconnected(7) is None  # nothing left on that fd
    assert len(t) == 0


def test_a_request_read_after_its_connection_closed_is_from_a_gone_client():
    """The CI failure: send, close, and the close is reported before the request is read."""
    t = PeerTable()
    t.accepted(7)
    assert t.disconnected(7) is None  # nobody heard on it yet
    assert t.seen(7, zid(1)) == [zid(1)]
    # ... and so is every later request of that client, even after the fd is reused.
    t.accepted(7)
    assert t.seen(7, zid(1)) == [zid(1)]
    assert t.seen(7, zid(2)) == []  # the new connection's client is alive


def test_a_request_after_its_own_reported_disconnect_is_dropped():
    t = PeerTable()
    t.accepted(7)
    t.seen(7, zid(1))
    assert t.disconnected(7) == zid(1)
    assert t.seen(7, zid(1)) == [zid(1)]


def test_a_reused_fd_goes_to_the_new_connection():
    t = PeerTable()
    t.accepted(7)
    t.seen(7, zid(1))
    assert t.disconnected(7) == zid(1)
    assert t.accepted(7) is None
    assert t.seen(7, zid(2)) == []
    assert t.disconnected(7) == zid(2)


def test_a_trailing_request_and_a_new_client_on_one_fd_in_either_order():
    """Old connection closed unheard, a new one on the same fd: the routing ids decide."""
    for first, second in ((zid(1), zid(2)), (zid(2), zid(1))):
        t = PeerTable()
        t.accepted(7)
        t.disconnected(7)
        t.accepted(7)
        got = [t.seen(7, first), t.seen(7, second)]
        gone = [g for g in got for g in g]
        assert gone == [zid(1)], (first, got)  # the old client, whichever spoke first
        assert t.disconnected(7) == zid(2)  # the new client is the one left on the fd


def test_an_open_connection_nobody_reported_closed_is_closed_by_the_next_accept():
    t = PeerTable()
    t.accepted(7)
    t.seen(7, zid(1))
    assert t.accepted(7) == zid(1)


def test_a_lost_accept_event_is_taken_as_an_open_connection():
    t = PeerTable()
    assert t.seen(9, zid(1)) == []
    assert t.disconnected(9) == zid(1)


def test_chosen_routing_ids_may_reconnect_and_are_never_guessed_gone():
    t = PeerTable()
    t.accepted(7)
    t.seen(7, b"artist")
    assert t.disconnected(7) == b"artist"
    t.accepted(8)
    assert t.seen(8, b"artist") == []  # it came back on a new connection
    t.accepted(7)
    t.seen(7, b"other")
    t.disconnected(7)
    t.accepted(7)
    t.seen(7, b"third")
    assert t.seen(7, b"fourth") == []  # cannot tell which is older: cancel nobody


def test_a_chosen_id_that_moved_is_not_taken_away_by_its_old_connection_closing():
    t = PeerTable()
    t.accepted(7)
    t.seen(7, b"artist")
    t.accepted(9)
    assert t.seen(9, b"artist") == []  # reconnected before the old connection was reported
    assert t.disconnected(7) is None
    assert t.seen(9, b"artist") == []
    assert t.disconnected(9) == b"artist"


def test_back_to_back_clients_are_never_cancelled(fresh_daemon):
    """Close a client, connect the next at once, many times: each job must still run.

    The OS hands the new connection the old one's fd, which is the race daemon/peers.py
    exists for.
    """
    ctx = zmq.Context.instance()
    for i in range(40):
        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(fresh_daemon.endpoint)
        frames = build_request(f"r{i}", "sleep", {"seconds": 0.01})
        sock.send_multipart(frames)
        reply: dict = {}
        while sock.poll(5000):
            reply = json.loads(sock.recv_multipart()[0])
            if reply["event"] != "progress":
                break
        sock.close()
        assert reply.get("event") == "result", (i, reply)


def test_clients_that_send_and_leave_at_once_are_not_served(fresh_daemon):
    """A big request, then close: the close is often reported before the request is read.

    libzmq receives the request and sees the close on its own thread, so the loop finds
    both together. On the loop before daemon/peers.py tracked accepts, half of these jobs
    ran for 30 s for nobody (measured: 5 of 10, then 4 of 10 compressed); CI hit it once.
    Here it failed 3 runs in 3 on that loop.
    """
    ctx = zmq.Context.instance()
    drawing = np.full((2048, 2048, 4), 255, np.uint8)

    def gone_logged(rid: str) -> bool:
        return any("client gone" in x and f'"{rid}"' in x for x in fresh_daemon.log().splitlines())

    missed = []
    for i in range(6):  # one at a time, so that no fd reuse hands the answer over
        rid = f"doomed-{i}"
        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 5000)  # let the frames leave before the close
        sock.connect(fresh_daemon.endpoint)
        sock.send_multipart(build_request(rid, "sleep", {"seconds": 30.0}, [("image", drawing)]))
        sock.close()
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline and not gone_logged(rid):
            time.sleep(0.02)
        if not gone_logged(rid):
            missed.append(rid)
    assert not missed, fresh_daemon.log()[-3000:]
    deadline = time.monotonic() + 10
    with Client(fresh_daemon.endpoint) as c:
        while time.monotonic() < deadline and c.call("info").result["jobs_in_flight"]:
            time.sleep(0.05)
        assert c.call("info").result["jobs_in_flight"] == 0
