"""The plug-in's transports (pure-Python ZMTP and pyzmq) against the real daemon subprocess."""

from __future__ import annotations

import socket
import struct
import threading
import time

import pytest
from daemon_harness import free_port, start_daemon, stop_daemon

from gimp_plugin.dhi import zmtp
from gimp_plugin.dhi.dhi_client import (
    Buffer,
    Client,
    DaemonError,
    DaemonLost,
    DaemonUnavailable,
    ReplyTimeout,
    build_request,
    parse_reply,
)

TRANSPORTS = ["zmtp", "pyzmq"]


def jobs_in_flight(endpoint: str) -> int:
    with Client(endpoint, transport="zmtp") as c:
        return c.call("info").result["jobs_in_flight"]


def wait_until(pred, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


# ---- framing, from the spec -------------------------------------------------------------


def test_short_and_long_frames():
    assert zmtp.encode_frame(b"x" * 255) == b"\x00\xff" + b"x" * 255
    long = zmtp.encode_frame(b"y" * 256, zmtp.FLAG_MORE)
    assert long[:9] == bytes([zmtp.FLAG_MORE | zmtp.FLAG_LONG]) + struct.pack("!Q", 256)
    assert zmtp.encode_frame(b"") == b"\x00\x00"


def test_greeting_layout():
    g = zmtp.greeting()
    assert len(g) == 64 and g[0] == 0xFF and g[9] == 0x7F
    assert g[10:12] == bytes([3, 1]) and g[12:16] == b"NULL" and g[32] == 0


def test_ready_metadata_round_trip():
    props = {b"Socket-Type": b"DEALER", b"Identity": b""}
    assert zmtp.decode_properties(zmtp.encode_properties(props)) == {
        b"socket-type": b"DEALER",
        b"identity": b"",
    }
    with pytest.raises(zmtp.HandshakeError):
        zmtp.decode_properties(b"\x0bSocket-Type\x00\x00\x00\x09DEA")


@pytest.mark.parametrize(
    "endpoint",
    ["udp://127.0.0.1:1", "tcp://127.0.0.1", "tcp://:5555", "127.0.0.1:5555", "tcp://h:x"],
)
def test_bad_endpoints_are_named(endpoint):
    with pytest.raises(ValueError, match="endpoint"):
        zmtp.parse_endpoint(endpoint)


# ---- against the daemon -------------------------------------------------------------------


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_ping_round_trip(daemon, transport):
    with Client(daemon.endpoint, transport=transport) as c:
        assert c.connect()["protocol"] == 1
        assert c.transport == transport
        assert {"ping", "info", "sleep", "echo"} <= c.operations()


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize(
    "shape", [(1, 1, 1), (1, 255, 1), (1, 256, 1), (37, 53, 3), (1024, 1024, 4)]
)
def test_multipart_buffers_echo_exactly(daemon, transport, shape):
    n = shape[0] * shape[1] * shape[2]
    data = bytes((i * 7 + 3) % 256 for i in range(min(n, 4096))) * (n // 4096 + 1)
    bufs = [Buffer("a", "uint8", shape, data[:n]), Buffer("b", "float32", (2, 2, 1), bytes(16))]
    with Client(daemon.endpoint, transport=transport) as c:
        reply = c.call("echo", {"k": [1, "two"]}, bufs)
    assert reply.result == {"args": {"k": [1, "two"]}}
    assert reply.buffers["a"].shape == shape and reply.buffers["a"].data == data[:n]
    assert reply.buffers["b"].dtype == "float32" and reply.buffers["b"].data == bytes(16)


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_progress_events_in_order(daemon, transport):
    seen = []
    with Client(daemon.endpoint, transport=transport) as c:
        reply = c.call("sleep", {"seconds": 0.3}, on_progress=seen.append)
    assert reply.result == {"slept": 0.3}
    fractions = [p.fraction for p in seen]
    assert len(fractions) >= 3 and fractions == sorted(fractions) and fractions[-1] == 1.0
    assert {p.stage for p in seen} <= {"sleeping", "done"}


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_error_reply_carries_code(daemon, transport):
    with Client(daemon.endpoint, transport=transport) as c:
        with pytest.raises(DaemonError) as err:
            c.call("sleep", {"seconds": 500})
        assert err.value.code == "bad_input" and "seconds" in err.value.message
        with pytest.raises(DaemonError) as err:
            c.call("no-such-op")
        assert err.value.code == "unknown_op"
        assert c.call("ping").result["protocol"] == 1  # the connection is still good


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_timeout_is_bounded_and_cancels_the_job(daemon, transport):
    with Client(daemon.endpoint, transport=transport) as c:
        t0 = time.monotonic()
        with pytest.raises(ReplyTimeout, match="within 0.4 s"):
            c.call("sleep", {"seconds": 20}, timeout=0.4)
        assert time.monotonic() - t0 < 2.0
        assert wait_until(lambda: jobs_in_flight(daemon.endpoint) == 0)


def test_recv_timeout_returns_none(daemon):
    with zmtp.ZmtpDealer(daemon.endpoint) as d:
        t0 = time.monotonic()
        assert d.recv(0.2) is None
        assert 0.15 < time.monotonic() - t0 < 1.0


def test_pings_are_answered_while_idle(daemon):
    """The daemon drops a peer silent for 6 s after its PING; we must stay connected."""
    with zmtp.ZmtpDealer(daemon.endpoint) as d:
        time.sleep(7.0)
        assert d.pings >= 2
        d.send(build_request("after-idle", "ping", {}, ()))
        frames = d.recv(5.0)
        assert frames is not None
        header, _ = parse_reply(frames)
        assert header["id"] == "after-idle" and header["event"] == "result"


def test_disconnect_cancels_the_job(daemon):
    d = zmtp.ZmtpDealer(daemon.endpoint)
    d.send(build_request("gimp-killed", "sleep", {"seconds": 30}, ()))
    assert d.recv(5.0) is not None  # first progress event: the job runs
    assert jobs_in_flight(daemon.endpoint) == 1
    d.close()  # what GIMP does when the user cancels: the plug-in process dies
    assert wait_until(lambda: jobs_in_flight(daemon.endpoint) == 0)
    assert wait_until(lambda: "gimp-killed" in daemon.log() and "client gone" in daemon.log())


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_daemon_down_names_the_command(transport):
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    with pytest.raises(DaemonUnavailable) as err:
        Client(endpoint, transport=transport, connect_timeout=1.0).connect()
    assert time.monotonic() - t0 < 3.0
    assert f"dhi serve --bind {endpoint}" in err.value.message


@pytest.mark.slow
@pytest.mark.parametrize(
    ("transport", "how"), [("zmtp", "killed"), ("pyzmq", "restarted"), ("zmtp", "stopped")]
)
def test_daemon_gone_mid_job(tmp_path, transport, how):
    """Killed (or killed and restarted at the same address, which pyzmq would silently
    reconnect to) is DaemonLost; a clean stop says it is shutting down. None hangs."""
    d = start_daemon(tmp_path)
    endpoint = d.endpoint
    result: dict[str, BaseException] = {}

    def work() -> None:
        try:
            with Client(endpoint, transport=transport, liveness=8.0) as c:
                c.call("sleep", {"seconds": 30}, timeout=60)
        except BaseException as exc:  # noqa: BLE001 - inspected below
            result["exc"] = exc

    t = threading.Thread(target=work)
    t.start()
    assert wait_until(lambda: jobs_in_flight(endpoint) == 1, 20)
    if how == "stopped":
        stop_daemon(d)
    else:
        d.proc.kill()
        d.proc.wait()
    d2 = start_daemon(tmp_path, endpoint=endpoint) if how == "restarted" else None
    try:
        t.join(20)
        assert not t.is_alive(), "the client hung after the daemon went away"
        exc = result.get("exc")
        if how == "stopped":
            assert isinstance(exc, DaemonError) and exc.code == "cancelled", result
            assert "shutting down" in exc.message
        else:
            assert isinstance(exc, DaemonLost), result
            assert "went away mid-job" in str(exc)
    finally:
        if d2 is not None:
            stop_daemon(d2)


def test_not_a_zeromq_peer_fails_fast():
    """Something else on the port (here: a server that never speaks) must not hang us."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    endpoint = f"tcp://127.0.0.1:{srv.getsockname()[1]}"
    try:
        t0 = time.monotonic()
        with pytest.raises(DaemonUnavailable):
            Client(endpoint, transport="zmtp", connect_timeout=0.5).connect()
        assert time.monotonic() - t0 < 2.0
    finally:
        srv.close()


def test_http_server_is_refused_clearly():
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    endpoint = f"tcp://127.0.0.1:{srv.getsockname()[1]}"

    def answer() -> None:
        conn, _ = srv.accept()
        conn.recv(64)
        conn.sendall(b"HTTP/1.1 400 Bad Request\r\n\r\n" + b" " * 64)
        time.sleep(0.5)
        conn.close()

    t = threading.Thread(target=answer, daemon=True)
    t.start()
    try:
        with pytest.raises(DaemonUnavailable, match="not a ZeroMQ socket"):
            Client(endpoint, transport="zmtp", connect_timeout=2.0).connect()
    finally:
        srv.close()
