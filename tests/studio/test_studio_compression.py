"""Per-buffer compression in protocol v1 (daemon/PROTOCOL.md, "Compressed buffers"): the
codec functions, then a real daemon on loopback (echo, accept, bombs, lies, corrupt streams,
unknown codecs), CURVE with compression, and the GIMP plug-in's client against the daemon."""

from __future__ import annotations

import json
import time
import zlib

import numpy as np
import pytest
import zmq
import zstandard
from daemon_harness import start_daemon, stop_daemon
from studio_harness import isolate_client_config, start_curve_daemon
from test_studio_netns import netns, run_in_ns  # noqa: F401 - netns is a fixture

from daemon.client import Client, ClientConfigError, codec_for, compress_mode
from daemon.protocol import (
    BadRequest,
    Limits,
    TooLarge,
    build_request,
    build_result,
    compress_frame,
    compress_reply,
    decompress_frame,
    encode_buffers,
    parse_reply,
    parse_request,
    pick_codec,
)
from gimp_plugin.dhi import dhi_client

CODECS = ["zstd", "zlib"]


@pytest.fixture(autouse=True)
def no_user_config(monkeypatch, tmp_path):
    isolate_client_config(monkeypatch, tmp_path)
    monkeypatch.delenv("DHI_COMPRESS", raising=False)


def line_drawing(h: int = 256, w: int = 256) -> np.ndarray:
    """Black strokes on white, RGBA with opaque alpha: compresses well, like a contour."""
    img = np.full((h, w, 4), 255, np.uint8)
    img[h // 4 : h // 4 + 3, :, :3] = 0
    img[:, w // 3 : w // 3 + 2, :3] = 0
    return img


def noise(h: int = 256, w: int = 256) -> np.ndarray:
    return np.random.default_rng(7).integers(0, 256, (h, w, 4), dtype=np.uint8)


def header(spec: dict, rid: str = "t", op: str = "echo", **extra) -> bytes:
    return json.dumps({"dhi": 1, "id": rid, "op": op, "buffers": [spec], **extra}).encode()


def spec(shape=(8, 8, 4), codec="zstd") -> dict:
    return {"name": "image", "dtype": "uint8", "shape": list(shape), "codec": codec}


def corrupted(codec: str) -> bytes:
    """A 32x32x4 buffer's stream with one byte flipped in its middle (zstd: checksummed)."""
    img = np.random.default_rng(3).integers(0, 4, (32, 32, 4), dtype=np.uint8)
    stream = bytearray(compress_frame(codec, img))
    stream[len(stream) // 2] ^= 0xFF
    return bytes(stream)


def zstd_zeros_stream(n: int) -> bytes:
    """n zero bytes as one zstd frame that does not state its size (streamed)."""
    c = zstandard.ZstdCompressor(level=1).compressobj()
    chunk = bytes(4 << 20)
    return b"".join(c.compress(chunk) for _ in range(n // len(chunk))) + c.flush()


def zlib_zeros_stream(n: int) -> bytes:
    c = zlib.compressobj(9)
    chunk = bytes(4 << 20)
    return b"".join(c.compress(chunk) for _ in range(n // len(chunk))) + c.flush()


@pytest.fixture(scope="module")
def bombs() -> dict[str, bytes]:
    return {
        "zstd": zstd_zeros_stream(1 << 30),  # 1 GiB of zeros in ~32 KB
        "zstd-sized": zstandard.ZstdCompressor().compress(bytes(64 << 20)),  # says 64 MiB
        "zlib": zlib_zeros_stream(64 << 20),  # 64 MiB in ~64 KB (zlib tops out at ~1000:1)
    }


# ---- the codec functions ----------------------------------------------------------------------


@pytest.mark.parametrize("codec", CODECS)
def test_request_round_trip_through_the_codec(codec):
    img = line_drawing()
    frames = build_request("r1", "echo", {}, [("image", img)], codec, ["zstd"])
    head = json.loads(frames[0])
    assert head["buffers"][0]["codec"] == codec and head["accept"] == ["zstd"]
    assert len(frames[1]) < img.nbytes // 4
    req = parse_request(frames, Limits())
    assert np.array_equal(req.buffers["image"], img)
    assert not req.buffers["image"].flags.writeable  # like a raw frame's view
    assert req.accept == ("zstd",)


def test_raw_stays_the_default_and_valid():
    img = line_drawing()
    frames = build_request("r1", "echo", {}, [("image", img)])
    head = json.loads(frames[0])
    assert "codec" not in head["buffers"][0] and "accept" not in head
    assert memoryview(frames[1]).nbytes == img.nbytes
    assert np.array_equal(parse_request(frames, Limits()).buffers["image"], img)


@pytest.mark.parametrize("codec", CODECS)
def test_what_does_not_pay_is_sent_raw(codec):
    mask = np.zeros((64, 64, 3), np.float32)  # compressible, but float32 stays raw
    specs, frames = encode_buffers([("noise", noise()), ("masks", mask)], codec)
    assert [s.get("codec") for s in specs] == [None, None]
    assert [memoryview(f).nbytes for f in frames] == [noise().nbytes, mask.nbytes]


@pytest.mark.parametrize("codec", CODECS)
def test_result_compression_and_reply_decoding(codec):
    img = line_drawing()
    raw = build_result("r1", {"ok": 1}, [("layer", img), ("masks", np.ones((4, 4, 3), "f4"))])
    frames = compress_reply(raw, codec)
    head = json.loads(frames[0])
    assert [b.get("codec") for b in head["buffers"]] == [codec, None]
    got_head, buffers = parse_reply(frames)
    assert got_head["result"] == {"ok": 1}
    assert np.array_equal(buffers["layer"], img)
    assert compress_reply(raw, None) is raw
    err = [json.dumps({"dhi": 1, "id": "r1", "event": "error"}).encode()]
    assert compress_reply(err, codec) is err


def test_pick_codec_takes_the_clients_first_known():
    assert pick_codec(["zlib", "zstd"]) == "zlib"
    assert pick_codec(["lz4", "zstd"]) == "zstd"
    assert pick_codec(["lz4"]) is None and pick_codec([]) is None


@pytest.mark.parametrize("kind", ["zstd", "zstd-sized", "zlib"])
def test_bombs_are_stopped_at_the_declared_size(bombs, kind):
    codec = kind.split("-")[0]
    with pytest.raises(BadRequest, match=r"image.*(decodes to more|frame holds 67108864)"):
        decompress_frame(codec, bombs[kind], 256, "buffers[0] ('image')")


@pytest.mark.parametrize("codec", CODECS)
def test_short_corrupt_and_truncated_streams(codec):
    enc = zstandard.ZstdCompressor().compress if codec == "zstd" else zlib.compress
    with pytest.raises(BadRequest, match="frame holds 100|decodes to only 100"):
        decompress_frame(codec, enc(bytes(100)), 256, "image")
    with pytest.raises(BadRequest, match=f"not a valid {codec} stream"):
        decompress_frame(codec, b"this is not compressed", 256, "image")
    stream = enc(np.random.default_rng(1).integers(0, 4, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(BadRequest, match=f"image.*(not a valid {codec}|decodes to only)"):
        decompress_frame(codec, stream[: len(stream) // 2], 4096, "image")


def test_parse_request_rejections():
    limits = Limits()
    with pytest.raises(BadRequest, match="unknown codec 'lz4'; known: zstd, zlib"):
        parse_request([header(spec(codec="lz4")), b"x"], limits)
    with pytest.raises(TooLarge, match="pixels; the limit"):  # checked before decoding
        parse_request([header(spec((100_000, 100_000, 4))), b"x"], limits)
    small = Limits(max_message_bytes=1000)
    with pytest.raises(TooLarge, match="total 4096 bytes"):  # the decoded size counts
        parse_request([header(spec((32, 32, 4))), zlib.compress(bytes(4096))], small)
    with pytest.raises(BadRequest, match='"accept" must be a list'):
        parse_request([header(spec(), accept="zstd"), b"x"], limits)


def test_deferred_decoding_gives_the_same_request():
    """parse_request(decode=False) checks everything but the streams; decode() then yields
    the buffers a full parse gives, in the declared order, or the same error."""
    img, grey = line_drawing(), line_drawing()[:, :, :1].copy()
    bufs = [("a", grey), ("image", img), ("z", grey)]
    frames = build_request("r", "echo", {}, bufs, "zstd")
    frames[3] = grey.tobytes()  # mix one raw buffer in between compressed ones
    head = json.loads(frames[0])
    head["buffers"][2].pop("codec")
    frames[0] = json.dumps(head).encode()
    full = parse_request(frames, Limits())
    lazy = parse_request(frames, Limits(), decode=False)
    assert [e.spec.name for e in lazy.encoded] == ["a", "image"] and list(lazy.buffers) == ["z"]
    lazy.decode()
    assert not lazy.encoded and list(lazy.buffers) == list(full.buffers) == ["a", "image", "z"]
    for name, arr in full.buffers.items():
        assert np.array_equal(lazy.buffers[name], arr) and not lazy.buffers[name].flags.writeable
    bad = parse_request([header(spec((32, 32, 4))), corrupted("zstd")], Limits(), decode=False)
    with pytest.raises(BadRequest, match="Data corruption detected"):
        bad.decode()


def test_client_compress_setting(monkeypatch, tmp_path):
    assert codec_for("auto", "tcp://127.0.0.1:5555") is None
    assert codec_for("auto", "tcp://[::1]:5555") is None
    assert codec_for("auto", "ipc:///tmp/dhi.sock") is None
    assert codec_for("auto", "tcp://192.0.2.1:5555") == "zstd"  # remote: compress
    assert codec_for("zlib", "tcp://127.0.0.1:5555") == "zlib"
    assert codec_for("off", "tcp://192.0.2.1:5555") is None
    assert compress_mode(None) == "auto"
    cfg = tmp_path / "client.toml"
    cfg.write_text('compress = "zlib"\n')
    monkeypatch.setenv("DHI_CLIENT_CONFIG", str(cfg))
    assert compress_mode(None) == "zlib"
    monkeypatch.setenv("DHI_COMPRESS", "off")  # the environment wins over the file
    assert compress_mode(None) == "off"
    assert compress_mode("zstd") == "zstd"  # and the argument over both
    with pytest.raises(ClientConfigError, match="one of auto, zstd, zlib, off"):
        compress_mode("lzma")


def test_cli_compress_option_reaches_every_client(monkeypatch):
    from daemon.cli import build_parser

    monkeypatch.setenv("DHI_COMPRESS", "auto")  # so monkeypatch restores what --compress sets
    args = build_parser().parse_args(["ping", "--compress", "zlib"])
    assert args.compress == "zlib"
    assert Client("tcp://127.0.0.1:1").compress == "zlib"


# ---- a real daemon -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    d = start_daemon(tmp_path_factory.mktemp("compression"), "--workers", "2", "--procs", "0")
    yield d
    stop_daemon(d)


@pytest.fixture
def raw_socket(served):
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, 60_000)  # generous: the CI machine may be busy
    sock.connect(served.endpoint)
    yield sock
    sock.close()


def exchange(sock, frames) -> tuple[dict, list[bytes]]:
    """Send `frames` (none: only read on) and return the final event, skipping progress."""
    if frames:
        sock.send_multipart(frames)
    while True:
        reply = sock.recv_multipart()
        head = json.loads(reply[0])
        if head["event"] != "progress":
            return head, reply[1:]


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as fh:
        return next(int(line.split()[1]) / 1024 for line in fh if line.startswith("VmRSS:"))


@pytest.mark.parametrize("codec", CODECS)
def test_client_echo_round_trip(served, codec):
    img = line_drawing(512, 384)
    with Client(served.endpoint, compress=codec) as c:
        assert c.codec == codec
        reply = c.call("echo", {"k": 1}, [("image", img), ("grey", img[:, :, :1].copy())])
    assert np.array_equal(reply.buffers["image"], img)
    assert np.array_equal(reply.buffers["grey"], img[:, :, :1])
    assert reply.result["args"] == {"k": 1}


def test_auto_sends_raw_on_loopback(served, raw_socket):
    with Client(served.endpoint) as c:
        assert c.compress == "auto" and c.codec is None
        assert np.array_equal(c.call("echo", {}, [("image", noise())]).buffers["image"], noise())


@pytest.mark.parametrize("accept", [["zstd", "zlib"], ["zlib"], ["lz4"]])
def test_accept_makes_the_daemon_compress_results(raw_socket, accept):
    img = line_drawing()
    head, frames = exchange(
        raw_socket, build_request("a1", "echo", {}, [("image", img)], None, accept)
    )
    want = next((c for c in accept if c in CODECS), None)
    assert head["event"] == "result" and head["buffers"][0].get("codec") == want
    assert (len(frames[0]) < img.nbytes) == (want is not None)
    assert np.array_equal(parse_reply([json.dumps(head).encode(), *frames])[1]["image"], img)


def test_accept_on_a_queued_op(served, raw_socket):
    """gnomon runs on a worker thread: its reply is compressed where the job finishes."""
    frames = build_request("g1", "gnomon", {"azimuth": 30, "elevation": 40}, (), None, ["zlib"])
    head, data = exchange(raw_socket, frames)
    assert head["event"] == "result", head
    assert head["buffers"][0]["codec"] == "zlib"
    hint = parse_reply([json.dumps(head).encode(), *data])[1]["hint"]
    with Client(served.endpoint) as c:
        plain = c.call("gnomon", {"azimuth": 30, "elevation": 40}).buffers["hint"]
    assert np.array_equal(hint, plain)


# echo is inline (decoded on the socket loop); sleep is queued (decoded off the loop first).
@pytest.mark.parametrize("op", ["echo", "sleep"])
def test_bad_streams_get_specific_errors_and_the_daemon_keeps_serving(
    served, raw_socket, bombs, op
):
    before = rss_mb(served.proc.pid)
    cases = [
        (spec(codec="zstd"), bombs["zstd"], "bad_request", "decodes to more than that"),
        (spec(codec="zstd"), bombs["zstd-sized"], "bad_request", "frame holds 67108864 bytes"),
        (spec(codec="zlib"), bombs["zlib"], "bad_request", "decodes to more than that"),
        (spec((100_000, 100_000, 4)), bombs["zstd"], "too_large", "pixels; the limit"),
        # lying shapes: 1024 bytes declared, 256 sent
        (
            spec((16, 16, 4), "zlib"),
            zlib.compress(bytes(256)),
            "bad_request",
            "decodes to only 256",
        ),
        (
            spec((16, 16, 4)),
            zstandard.ZstdCompressor().compress(bytes(256)),
            "bad_request",
            "frame holds 256 bytes",
        ),
        (
            spec(codec="zlib"),
            b"\x78\x9c definitely not deflate",
            "bad_request",
            "not a valid zlib stream",
        ),
        (spec(codec="zstd"), b"not a zstd frame", "bad_request", "not a valid zstd stream"),
        (spec((32, 32, 4)), corrupted("zstd"), "bad_request", "Data corruption detected"),
        (spec((32, 32, 4), "zlib"), corrupted("zlib"), "bad_request", "incorrect data check"),
        (spec(codec="lz4"), b"x", "bad_request", "known: zstd, zlib"),
    ]
    for i, (s, data, code, needle) in enumerate(cases):
        extra = {"args": {"seconds": 0}} if op == "sleep" else {}
        head, _ = exchange(raw_socket, [header(s, f"b{i}", op, **extra), data])
        assert head["event"] == "error" and head["id"] == f"b{i}", head
        assert head["error"]["code"] == code, (needle, head)
        assert needle in head["error"]["message"] and "image" in head["error"]["message"]
        head, _ = exchange(raw_socket, build_request(f"p{i}", "ping"))
        assert head["event"] == "result"
    assert served.alive()
    assert rss_mb(served.proc.pid) - before < 100  # a 1 GiB bomb was never inflated


def big_upload(rid: str, seconds: float, codec: str = "zlib") -> list:
    """A queued `sleep` carrying a 2048x2048 RGBA line drawing, compressed."""
    img = line_drawing(2048, 2048)
    return build_request(rid, "sleep", {"seconds": seconds}, [("image", img)], codec)


def test_compressed_uploads_to_queued_ops_run_and_are_decoded(served, raw_socket):
    raw_socket.send_multipart(big_upload("up1", 0.0))
    first = json.loads(raw_socket.recv_multipart()[0])
    assert (first["event"], first["stage"], first["fraction"]) == ("progress", "decoding", 0.0)
    head, _ = exchange(raw_socket, [])  # the rest of its events
    assert head["event"] == "result" and head["result"] == {"slept": 0.0}, head
    # The same id again, at once, while the first is done: a fresh job, not a duplicate.
    head, _ = exchange(raw_socket, big_upload("up1", 0.0, "zstd"))
    assert head["event"] == "result", head


def test_a_cancel_reaches_a_compressed_upload_wherever_it_is(served, raw_socket):
    """Sent back to back, the cancel finds the job while it decodes or once it is queued or
    running: either way it ends `cancelled`, and nothing is left in flight."""
    raw_socket.send_multipart(big_upload("up2", 30.0))
    raw_socket.send_multipart(build_request("c2", "cancel", {"target": "up2"}))
    seen = {}
    while len(seen) < 2:
        head = json.loads(raw_socket.recv_multipart()[0])
        if head["event"] != "progress":
            seen[head["id"]] = head
    assert seen["c2"]["event"] == "result" and seen["c2"]["result"] == {"cancelled": "up2"}
    assert seen["up2"]["event"] == "error" and seen["up2"]["error"]["code"] == "cancelled"
    with Client(served.endpoint) as c:
        assert c.call("stats").result["decoding"] == 0


def test_an_upload_whose_client_leaves_is_never_run(served):
    """A client that sends a big compressed job and vanishes: the job is dropped (while
    decoding) or cancelled (once admitted); the daemon ends with nothing in flight."""
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 2000)  # let the frames leave before the close
    sock.connect(served.endpoint)
    sock.send_multipart(big_upload("doomed-upload", 30.0))
    sock.close()

    def gone_logged() -> bool:
        return any("client gone" in x and "doomed-upload" in x for x in served.log().splitlines())

    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and not gone_logged():
        time.sleep(0.05)
    assert gone_logged()
    with Client(served.endpoint) as c:
        while time.monotonic() < deadline and c.call("info").result["jobs_in_flight"]:
            time.sleep(0.05)
        assert c.call("info").result["jobs_in_flight"] == 0


def test_curve_daemon_with_compression(tmp_path):
    d = start_curve_daemon(tmp_path)
    try:
        img = line_drawing(1024, 1024)
        k = d.keys
        for codec in CODECS:
            with Client(
                d.endpoint,
                server_key=str(k.server_public),
                client_key=str(k.client_secret),
                compress=codec,
            ) as c:
                assert c.codec == codec
                assert np.array_equal(c.call("echo", {}, [("image", img)]).buffers["image"], img)
                assert c.call("info").result["curve"] is True
    finally:
        stop_daemon(d)


# ---- the GIMP plug-in's client ------------------------------------------------------------------


@pytest.mark.parametrize(("transport", "codec"), [("zmtp", "zlib"), ("pyzmq", "zstd")])
def test_gimp_client_compression_interoperates(served, transport, codec):
    img = line_drawing(300, 200)
    buf = dhi_client.Buffer("image", "uint8", img.shape, img.tobytes())
    with dhi_client.Client(served.endpoint, transport=transport, compress=codec) as c:
        assert c.codec == codec
        reply = c.call("echo", {}, [buf])
    assert reply.buffers["image"].data == img.tobytes()
    frames = dhi_client.build_request("x", "echo", {}, [buf], codec)
    head = json.loads(frames[0])
    assert head["buffers"][0]["codec"] == codec and codec in head["accept"]
    assert len(frames[1]) < img.nbytes // 4


def test_gimp_client_rules_match_the_daemons(monkeypatch):
    assert dhi_client.codec_for("auto", "tcp://127.0.0.1:5555") is None
    assert dhi_client.codec_for("auto", "tcp://192.0.2.1:5555") == "zstd"
    monkeypatch.setattr(dhi_client, "_zstd", None)  # GIMP's Python without zstandard
    assert dhi_client.codec_for("auto", "tcp://192.0.2.1:5555") == "zlib"
    with pytest.raises(dhi_client.KeyConfigError, match="no zstandard"):
        dhi_client.compress_mode("zstd")
    with pytest.raises(dhi_client.DaemonError, match="does not decode to its declared"):
        dhi_client.decompress_data("zlib", zlib.compress(bytes(1 << 20)), 64, "layer")
    assert dhi_client.compress_data("zlib", noise().tobytes()) is None  # probe says no


# ---- a remote client: auto compresses (slow tier: a network namespace, like test_studio_netns)

NS_CLIENT = """
import json, sys
import numpy as np
from daemon.client import Client
from gimp_plugin.dhi import dhi_client
img = np.full((512, 512, 4), 255, np.uint8)
img[100:104, :, :3] = 0
out = {}
with Client(sys.argv[1], timeout=60, connect_timeout=30) as c:
    r = c.call("echo", {}, [("image", img)])
    out["client"] = {"codec": c.codec, "equal": bool(np.array_equal(r.buffers["image"], img))}
buf = dhi_client.Buffer("image", "uint8", img.shape, img.tobytes())
with dhi_client.Client(sys.argv[1], transport="pyzmq", connect_timeout=30) as c:
    r = c.call("echo", {}, [buf])
    out["gimp"] = {"codec": c.codec, "equal": r.buffers["image"].data == img.tobytes()}
print(json.dumps(out))
"""


@pytest.mark.slow
def test_remote_client_compresses_by_default(netns, tmp_path):  # noqa: F811 - the fixture
    from daemon_harness import free_port
    from studio_harness import make_keys

    ns, host_ip, _ = netns
    keys = make_keys(tmp_path)
    d = start_daemon(
        tmp_path,
        "--curve-dir",
        str(keys.curve_dir),
        "--procs",
        "0",
        endpoint=f"tcp://{host_ip}:{free_port()}",
    )
    try:
        env = {
            "DHI_SERVER_KEY": str(keys.server_public),
            "DHI_CLIENT_KEY": str(keys.client_secret),
            "DHI_CLIENT_CONFIG": str(tmp_path / "none.toml"),
        }
        out = run_in_ns(ns, d.endpoint, env, tmp_path, client=NS_CLIENT)
        assert out["client"] == {"codec": "zstd", "equal": True}, out
        assert out["gimp"] == {"codec": "zstd", "equal": True}, out
    finally:
        stop_daemon(d)
