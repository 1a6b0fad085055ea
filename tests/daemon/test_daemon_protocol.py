"""Protocol v1 against the real daemon in a subprocess, over real sockets."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import zmq

from daemon.client import Client, DaemonUnavailable, DHIError, Progress, Reply
from daemon.protocol import PROTOCOL, build_request


def raw_socket(endpoint: str) -> zmq.Socket:
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    return sock


def exchange(sock: zmq.Socket, frames: list[bytes], timeout_ms: int = 5000) -> dict:
    sock.send_multipart(frames)
    assert sock.poll(timeout_ms), "the daemon did not answer"
    reply = sock.recv_multipart()
    return json.loads(reply[0])


def test_ping_and_info(daemon):
    with Client(daemon.endpoint) as c:
        assert c.ping()["protocol"] == PROTOCOL
        info = c.info()
    names = {o["name"] for o in info["operations"]}
    assert {"ping", "info", "cancel", "sleep"} <= names
    assert info["limits"]["max_pixels"] > 0
    assert isinstance(info["models"], list)
    # The suite pins ONNX Runtime (tests/conftest.py); the daemon says what it will use.
    assert info["backends"]["segmentation"] == info["backends"]["hatching"] == "onnxruntime"
    assert info["backends"]["cpu_bf16_native"] in (True, False)


def test_progress_then_result(daemon):
    with Client(daemon.endpoint) as c:
        events = list(c.stream("sleep", {"seconds": 0.3}))
    assert all(isinstance(e, Progress) for e in events[:-1])
    assert len(events) > 2
    fractions = [e.fraction for e in events[:-1]]
    assert fractions == sorted(fractions)
    assert isinstance(events[-1], Reply) and events[-1].result == {"slept": 0.3}


def test_cancel_from_same_client(daemon):
    with Client(daemon.endpoint) as c:
        c.ensure_connected()
        rid = c.send("sleep", {"seconds": 30})
        it = c.events(rid)
        assert isinstance(next(it), Progress)
        assert c.cancel(rid).result == {"cancelled": rid}
        with pytest.raises(DHIError) as err:
            for _ in it:
                pass
    assert err.value.code == "cancelled"


def test_cancel_from_second_client(daemon):
    with Client(daemon.endpoint) as a, Client(daemon.endpoint) as b:
        a.ensure_connected()
        rid = a.send("sleep", {"seconds": 30}, rid="handover-job-1")
        next(a.events(rid))
        b.cancel(rid)
        with pytest.raises(DHIError) as err:
            for _ in a.events(rid):
                pass
    assert err.value.code == "cancelled"


def test_cancel_unknown_target(daemon):
    with Client(daemon.endpoint) as c, pytest.raises(DHIError) as err:
        c.call("cancel", {"target": "nothing-like-this"})
    assert err.value.code == "bad_input" and "nothing-like-this" in err.value.message


def test_disconnect_cancels_jobs(fresh_daemon):
    c = Client(fresh_daemon.endpoint)
    c.ensure_connected()
    rid = c.send("sleep", {"seconds": 30}, rid="doomed-job")
    next(c.events(rid))
    c.close()  # like GIMP killing the plug-in
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and "client gone" not in fresh_daemon.log():
        time.sleep(0.05)
    assert "doomed-job" in fresh_daemon.log()
    with Client(fresh_daemon.endpoint) as c2:
        assert c2.info()["jobs_in_flight"] == 0


def test_buffers_round_trip_through_op_validation(daemon):
    img = np.random.default_rng(0).integers(0, 255, (64, 48, 4), dtype=np.uint8)
    with Client(daemon.endpoint) as c, pytest.raises(DHIError) as err:
        c.call("nope", {}, [("image", img)])
    assert err.value.code == "unknown_op" and "ping" in err.value.message


@pytest.mark.parametrize(
    ("frames", "code", "needle"),
    [
        ([b"not json"], "bad_request", "not valid JSON"),
        ([b"\xff\xfe"], "bad_request", "UTF-8"),
        ([b"[1, 2]"], "bad_request", "JSON object"),
        ([b'{"dhi": 1, "op": "ping"}'], "bad_request", '"id"'),
        ([b'{"dhi": 2, "id": "x", "op": "ping"}'], "bad_request", '"dhi"'),
        ([b'{"dhi": 1, "id": "x"}'], "bad_request", '"op"'),
        ([b'{"dhi": 1, "id": "x", "op": "ping", "args": []}'], "bad_request", '"args"'),
        ([b'{"dhi": 1, "id": "x", "op": "sleep", "args": {"seconds": NaN}}'], "bad_request", "NaN"),
        (
            [b'{"dhi": 1, "id": "x", "op": "sleep", "args": {"seconds": "a"}}'],
            "bad_input",
            "seconds",
        ),
        (
            [b'{"dhi": 1, "id": "x", "op": "sleep", "args": {"seconds": 1e9}}'],
            "bad_input",
            "seconds",
        ),
        ([b'{"dhi": 1, "id": "x", "op": "frobnicate"}'], "unknown_op", "frobnicate"),
    ],
)
def test_malformed_headers(daemon, frames, code, needle):
    sock = raw_socket(daemon.endpoint)
    try:
        reply = exchange(sock, frames)
    finally:
        sock.close()
    assert reply["event"] == "error"
    assert reply["error"]["code"] == code, reply
    assert needle in reply["error"]["message"], reply


def _header(buffers: list[dict], rid: str = "buf") -> bytes:
    return json.dumps({"dhi": 1, "id": rid, "op": "ping", "buffers": buffers}).encode()


@pytest.mark.parametrize(
    ("buffers", "data", "code", "needle"),
    [
        ([{"name": "a", "dtype": "uint8", "shape": [2, 2, 1]}], [], "bad_request", "data frames"),
        ([], [b"xx"], "bad_request", "data frames"),
        ([{"name": "a", "dtype": "uint8", "shape": [2, 2, 1]}], [b"abc"], "bad_request", "4 bytes"),
        ([{"name": "a", "dtype": "uint8", "shape": [-2, 2, 1]}], [b""], "bad_request", "positive"),
        (
            [{"name": "a", "dtype": "uint8", "shape": [10**9, 10**9, 4]}],
            [b""],
            "too_large",
            "limit",
        ),
        (
            [{"name": "a", "dtype": "float64", "shape": [1, 1, 1]}],
            [b"12345678"],
            "bad_request",
            "dtype",
        ),
        # an unhashable dtype (found by the frame fuzz): a clear error, not `internal`
        ([{"name": "a", "dtype": [], "shape": [1, 1, 1]}], [b"x"], "bad_request", "dtype"),
        ([{"name": "a", "dtype": "uint8", "shape": [1, 1]}], [b"x"], "bad_request", "three"),
        (
            [{"name": "a", "dtype": "float32", "shape": [1, 1, 1]}],
            [np.array([np.nan], np.float32).tobytes()],
            "bad_request",
            "NaN",
        ),
    ],
)
def test_malformed_buffers(daemon, buffers, data, code, needle):
    sock = raw_socket(daemon.endpoint)
    try:
        reply = exchange(sock, [_header(buffers), *data])
    finally:
        sock.close()
    assert reply["id"] == "buf"
    assert reply["error"]["code"] == code, reply
    assert needle in reply["error"]["message"], reply


def test_too_many_jobs_is_busy(fresh_daemon):
    with Client(fresh_daemon.endpoint) as c:
        c.ensure_connected()
        ids = [c.send("sleep", {"seconds": 30}) for _ in range(8)]
        rid = c.send("sleep", {"seconds": 30})
        with pytest.raises(DHIError) as err:
            list(c.events(rid))
        assert err.value.code == "busy"
        for i in ids:
            c.cancel(i)


def test_thousand_requests_at_once(daemon):
    sock = raw_socket(daemon.endpoint)
    try:
        for i in range(1000):
            sock.send_multipart(build_request(f"p{i}", "ping"))
        seen = set()
        while len(seen) < 1000:
            assert sock.poll(10000), f"only {len(seen)} replies"
            reply = json.loads(sock.recv_multipart()[0])
            assert reply["event"] == "result"
            seen.add(reply["id"])
    finally:
        sock.close()
    assert seen == {f"p{i}" for i in range(1000)}


def test_sixteen_clients_fifty_requests(daemon):
    errors: list[str] = []

    def worker(k: int) -> None:
        try:
            with Client(daemon.endpoint) as c:
                c.ensure_connected()
                ids = [c.send("ping", rid=f"c{k}-r{i}") for i in range(50)]
                for rid in ids:
                    events = list(c.events(rid, timeout=20))
                    assert isinstance(events[-1], Reply) and events[-1].id == rid
        except Exception as exc:  # noqa: BLE001
            errors.append(f"client {k}: {exc!r}")

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors, errors


def test_no_daemon_gives_start_command(tmp_path):
    with (
        Client(f"ipc://{tmp_path}/nobody.sock", connect_timeout=0.5) as c,
        pytest.raises(DaemonUnavailable) as err,
    ):
        c.ping()
    assert "dhi serve --bind ipc://" in str(err.value)


def test_ipc_endpoint(tmp_path):
    from daemon_harness import start_daemon, stop_daemon

    d = start_daemon(tmp_path, endpoint=f"ipc://{tmp_path}/dhi.sock")
    try:
        with Client(d.endpoint) as c:
            assert c.ping()["protocol"] == PROTOCOL
    finally:
        assert stop_daemon(d) == 0


def test_sigterm_shuts_down_cleanly(tmp_path):
    from daemon_harness import start_daemon, stop_daemon

    d = start_daemon(tmp_path)
    with Client(d.endpoint) as c:
        c.ensure_connected()
        c.send("sleep", {"seconds": 30})
        time.sleep(0.2)
        assert stop_daemon(d) == 0
    assert "stopped" in d.log()
