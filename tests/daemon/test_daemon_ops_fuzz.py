"""Fuzz every registered operation's arguments and buffers: bad input is never `internal`."""

from __future__ import annotations

import json

import numpy as np
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from daemon.protocol import build_request

# Operations that legitimately run long (or drive hardware) are left out.
LONG = {"sleep", "plot", "bench_net"}
ARG_NAMES = [
    "azimuth",
    "elevation",
    "size",
    "texture",
    "variant",
    "seed",
    "beta",
    "tau",
    "lam",
    "i_max",
    "tolerance",
    "invert",
    "naive",
    "masks",
    "segmenter",
    "drawing",
    "profile",
    "format",
    "fit",
    "id",
    "target",
    "source",
    "name",
    "pause",
    "resolution",
    "keep_lines",
    "texture_scale",
    "seconds",
]
SCALAR = (
    st.none()
    | st.booleans()
    | st.integers(-(10**12), 10**12)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=12)
    | st.sampled_from(["dm", "sp", "diagonal", "seed-cnc", "svg", "gcode"])
)
VALUE = st.recursive(
    SCALAR,
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
    max_leaves=10,
)
ARGS = st.dictionaries(st.sampled_from(ARG_NAMES), VALUE, max_size=5)


@st.composite
def buffers(draw):
    out = []
    for i in range(draw(st.integers(0, 2))):
        name = draw(st.sampled_from(["image", "tex_high", "tex_mid", "x"])) + (
            "" if i == 0 else str(i)
        )
        h, w = draw(st.integers(1, 40)), draw(st.integers(1, 40))
        c = draw(st.sampled_from([1, 2, 3, 4]))
        dtype = draw(st.sampled_from([np.uint8, np.float32]))
        fill = draw(st.sampled_from([0, 255, None]))
        rng = np.random.default_rng(draw(st.integers(0, 1000)))
        arr = np.full((h, w, c), fill) if fill is not None else rng.integers(0, 256, (h, w, c))
        out.append((name, arr.astype(dtype)))
    return out


def test_fuzz_operation_arguments(daemon, tmp_path):
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(daemon.endpoint)
    sock.send_multipart(build_request("ops", "info"))
    assert sock.poll(10000)
    info = json.loads(sock.recv_multipart()[0])["result"]
    ops = sorted(o["name"] for o in info["operations"] if o["name"] not in LONG)
    counter = iter(range(10**9))

    @settings(
        max_examples=300, deadline=None, database=None, suppress_health_check=list(HealthCheck)
    )
    @given(st.sampled_from(ops), ARGS, buffers())
    def case(op, args, bufs):
        rid = f"f{next(counter)}"
        sock.send_multipart(build_request(rid, op, args, bufs))
        while True:
            assert sock.poll(60000), f"no answer from {op} {args}"
            reply = json.loads(sock.recv_multipart()[0])
            if reply["id"] == rid and reply["event"] != "progress":
                break
        if reply["event"] == "error":
            assert reply["error"]["code"] != "internal", (
                op,
                args,
                [b[1].shape for b in bufs],
                reply,
            )

    try:
        case()
    finally:
        sock.close()
    assert daemon.alive()
