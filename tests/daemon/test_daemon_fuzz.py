"""Hypothesis fuzz of frame 0 and the frame list: the daemon answers every case and survives."""

from __future__ import annotations

import json

import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from daemon.client import Client
from daemon.protocol import ERROR_CODES

JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4)
    ),
    max_leaves=12,
)
# Only quick operations (and names that are not operations): the fuzz must not start long jobs.
# Hypothesis also draws string constants found in the code base, so real operation names
# come up in `text()`: keep the ones that may legitimately run long out of it.
LONG = {"sleep", "plot", "bench_net", "vectorise", "hatch", "export", "contour_put", "gnomon"}
OPS = st.sampled_from(["ping", "info", "cancel", "no-such-op", ""]) | st.text(max_size=10).filter(
    lambda s: s not in LONG
)
SHAPE = st.lists(
    st.integers(min_value=-5, max_value=2**40) | st.floats() | st.text(max_size=2), max_size=4
)
SPEC = st.fixed_dictionaries(
    {},
    optional={
        "name": st.text(max_size=5) | JSON,
        "dtype": st.sampled_from(["uint8", "float32", "int64", ""]) | JSON,
        "shape": SHAPE | st.lists(st.integers(1, 4), min_size=3, max_size=3),
    },
)
HEADER = st.fixed_dictionaries(
    {},
    optional={
        "dhi": st.sampled_from([1, 1, 1, 0, 2, "1", True]),
        "id": st.text(min_size=1, max_size=12) | JSON,
        "op": OPS | JSON.filter(lambda v: not (isinstance(v, str) and v in LONG)),
        "args": st.dictionaries(st.sampled_from(["target", "seconds", "x"]), JSON) | JSON,
        "buffers": st.lists(SPEC, max_size=3) | JSON,
    },
)
FRAME0 = (
    HEADER.map(lambda h: json.dumps(h).encode())
    | JSON.map(lambda v: json.dumps(v).encode())
    | st.binary(max_size=64)
)
FRAMES = st.tuples(FRAME0, st.lists(st.binary(max_size=64), max_size=4))


def test_fuzz_frames(daemon):
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(daemon.endpoint)
    answered = 0

    @settings(
        max_examples=2000, deadline=None, database=None, suppress_health_check=list(HealthCheck)
    )
    @given(FRAMES)
    def case(frames):
        nonlocal answered
        frame0, rest = frames
        sock.send_multipart([frame0, *rest])
        assert sock.poll(5000), f"no answer to {frame0[:80]!r} + {len(rest)} frames"
        reply = json.loads(sock.recv_multipart()[0])
        assert reply["dhi"] == 1
        assert reply["event"] in ("result", "error")
        if reply["event"] == "error":
            # Any documented code except `internal`, which would be a daemon bug.
            assert reply["error"]["code"] in set(ERROR_CODES) - {"internal"}, reply
            assert reply["error"]["message"]
        answered += 1

    try:
        case()
    finally:
        sock.close()
    assert answered >= 2000
    assert daemon.alive()
    with Client(daemon.endpoint) as c:
        assert c.ping()["protocol"] == 1
