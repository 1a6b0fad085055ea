"""Disconnects cancel the right client's jobs, even when the OS reuses a closed fd."""

from __future__ import annotations

import json

import zmq

from daemon.peers import PeerTable
from daemon.protocol import build_request


def test_a_disconnect_names_the_client_on_that_fd():
    t = PeerTable()
    assert t.seen(7, b"a") is None
    assert t.seen(7, b"a") is None  # more requests on the same connection
    assert t.disconnected(7) == b"a"
    assert t.disconnected(7) is None  # nothing left on that fd
    assert len(t) == 0


def test_a_reused_fd_hands_over_and_the_late_event_is_ignored():
    t = PeerTable()
    t.seen(7, b"old")
    # The new client's request arrives before the old client's disconnect event.
    assert t.seen(7, b"new") == b"old"
    assert t.disconnected(7) is None  # the old connection's event: not the new client
    assert t.disconnected(7) == b"new"  # the new connection's own event


def test_an_event_read_in_time_leaves_nothing_stale():
    t = PeerTable()
    t.seen(7, b"old")
    assert t.disconnected(7) == b"old"
    assert t.seen(7, b"new") is None
    assert t.disconnected(7) == b"new"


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
