"""DHI protocol v1: parsing and building of multipart messages (see PROTOCOL.md).

Pure functions over bytes: no sockets here, so the server, the client and the
tests all share one definition of what a valid message is.
"""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

PROTOCOL = 1

DTYPES: dict[str, np.dtype] = {"uint8": np.dtype(np.uint8), "float32": np.dtype(np.float32)}

ERROR_CODES = (
    "bad_request",
    "bad_input",
    "too_large",
    "unknown_op",
    "busy",
    "cancelled",
    "internal",
)


@dataclass(frozen=True)
class Limits:
    """Safe defaults; every one can be changed on the command line of `dhi serve`."""

    max_pixels: int = 64 * 1024 * 1024  # per buffer, H * W
    max_channels: int = 4
    max_buffers: int = 8
    max_message_bytes: int = 512 * 1024 * 1024  # all frames of one request together
    max_header_bytes: int = 1024 * 1024  # frame 0
    max_jobs_per_client: int = 8
    max_jobs_total: int = 64
    max_id_length: int = 128

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class ProtocolError(Exception):
    """An error that goes back to the client as an `error` event."""

    def __init__(self, code: str, message: str, request_id: str | None = None) -> None:
        assert code in ERROR_CODES, code
        super().__init__(message)
        self.code = code
        self.message = message
        self.request_id = request_id


class BadRequest(ProtocolError):
    def __init__(self, message: str, request_id: str | None = None) -> None:
        super().__init__("bad_request", message, request_id)


class BadInput(ProtocolError):
    """Well-formed but unusable: raised by operations when validating their arguments."""

    def __init__(self, message: str, request_id: str | None = None) -> None:
        super().__init__("bad_input", message, request_id)


class TooLarge(ProtocolError):
    def __init__(self, message: str, request_id: str | None = None) -> None:
        super().__init__("too_large", message, request_id)


class Cancelled(ProtocolError):
    def __init__(self, message: str = "the job was cancelled", request_id: str | None = None):
        super().__init__("cancelled", message, request_id)


# ---- per-buffer compression (PROTOCOL.md, "Compressed buffers") -----------------------------

# The protocol's codecs, in the order the daemon prefers them. zstd needs the `zstandard`
# package (a runtime dependency); zlib is the standard library's, for clients without it.
CODECS: tuple[str, ...] = ("zstd", "zlib")
# Low levels: image buffers are sent once, so encode speed matters more than the last few
# percent of size (benchmarks/bench_studio.py --only curve measures both).
ZSTD_LEVEL = 1
ZLIB_LEVEL = 1
# A buffer is sent compressed only when that saves at least this fraction of its bytes.
MIN_SAVING = 1 / 16
# zlib spends ~70 ms per MiB failing to shrink noise (zstd notices in ~0.3 ms), so a sample
# is tried first: this many bytes from the middle of the buffer.
ZLIB_PROBE_BYTES = 64 * 1024

try:
    import zstandard as _zstd
except ImportError:  # pragma: no cover - a runtime dependency; zlib still works without it
    _zstd = None


def available_codecs() -> tuple[str, ...]:
    """The codecs this process can encode and decode, in preference order."""
    return tuple(c for c in CODECS if c != "zstd" or _zstd is not None)


def check_codec(codec: str | None) -> str | None:
    """`codec` if this process can use it (None = raw); ValueError naming the usable ones."""
    if codec is None or codec in available_codecs():
        return codec
    if codec == "zstd":
        raise ValueError(
            "codec zstd needs the zstandard package (pip install zstandard); "
            f"available here: {', '.join(available_codecs())}"
        )
    raise ValueError(f"unknown codec {codec!r}; known: {', '.join(CODECS)}")


def pick_codec(accept: tuple[str, ...] | list[str]) -> str | None:
    """The first codec a peer accepts that this process supports; None = send raw."""
    ours = available_codecs()
    return next((c for c in accept if c in ours), None)


def _compress(codec: str, data: memoryview) -> bytes:
    if codec == "zstd":
        assert _zstd is not None
        return _zstd.ZstdCompressor(level=ZSTD_LEVEL, write_checksum=True).compress(data)
    return zlib.compress(data, ZLIB_LEVEL)


def compress_frame(codec: str, data: Any) -> bytes | None:
    """`data` compressed with `codec`, or None when that would not pay (send it raw)."""
    view = memoryview(data).cast("B")
    n = view.nbytes
    if codec == "zlib" and n > 4 * ZLIB_PROBE_BYTES:
        start = (n - ZLIB_PROBE_BYTES) // 2
        probe = view[start : start + ZLIB_PROBE_BYTES]
        if len(zlib.compress(probe, ZLIB_LEVEL)) > (1 - MIN_SAVING) * ZLIB_PROBE_BYTES:
            return None
    out = _compress(codec, view)
    return out if len(out) <= (1 - MIN_SAVING) * n else None


def pack_frame(codec: str | None, dtype: str, frame: Any) -> tuple[Any, str | None]:
    """(frame to send, its codec): uint8 frames compressed where that pays, the rest raw.
    float32 buffers (soft masks) stay raw: their noisy mantissas shrink by ~10 %, not worth
    the encode time."""
    packed = compress_frame(codec, frame) if codec and dtype == "uint8" else None
    return (packed, codec) if packed is not None else (frame, None)


def decompress_frame(
    codec: str, data: Any, nbytes: int, where: str, rid: str | None = None
) -> np.ndarray:
    """A compressed frame decoded into exactly `nbytes` bytes (a uint8 array), never more.

    The output is bounded by the declared size, so a decompression bomb or a lying header
    costs at most `nbytes` of memory and gets a BadRequest naming the buffer."""
    view = memoryview(data).cast("B")
    declared = f"{where} declares {nbytes} bytes (its shape and dtype)"
    corrupt = f"{where} is not a valid {codec} stream"
    if codec == "zstd":
        assert _zstd is not None
        try:
            size = _zstd.frame_content_size(view)
        except _zstd.ZstdError as exc:
            raise BadRequest(f"{corrupt} ({exc})", rid) from None
        if size >= 0 and size != nbytes:  # the frame says its size: reject before decoding
            raise BadRequest(f"{declared}, but its zstd frame holds {size} bytes", rid)
        out = np.empty(nbytes, np.uint8)
        target = memoryview(out)
        got = 0
        try:
            with _zstd.ZstdDecompressor().stream_reader(view, read_across_frames=True) as reader:
                while got < nbytes:
                    n = reader.readinto(target[got:])
                    if not n:
                        break
                    got += n
                extra = reader.read(1) if got == nbytes else b""
        except _zstd.ZstdError as exc:
            raise BadRequest(f"{corrupt} ({exc})", rid) from None
    elif codec == "zlib":
        d = zlib.decompressobj()
        try:
            raw = d.decompress(view, nbytes)
            extra = b""
            if not d.eof and len(raw) == nbytes:
                extra = d.decompress(d.unconsumed_tail, 1)
            complete = d.eof
        except zlib.error as exc:
            raise BadRequest(f"{corrupt} ({exc})", rid) from None
        got = len(raw)
        out = np.frombuffer(raw, np.uint8)
        if not extra and got == nbytes and not complete:
            raise BadRequest(f"{corrupt} (the stream is truncated)", rid)
    else:
        raise BadRequest(f"{where}: unknown codec {codec!r}; known: {', '.join(CODECS)}", rid)
    if extra:
        raise BadRequest(f"{declared}, but its {codec} stream decodes to more than that", rid)
    if got != nbytes:
        raise BadRequest(
            f"{declared}, but its {codec} stream decodes to only {got} (truncated or wrong)", rid
        )
    return out


@dataclass
class BufferSpec:
    name: str
    dtype: str
    shape: tuple[int, ...]
    codec: str | None = None  # None: the frame holds the raw bytes

    @property
    def nbytes(self) -> int:
        return int(math.prod(self.shape)) * DTYPES[self.dtype].itemsize

    def as_json(self) -> dict[str, Any]:
        spec: dict[str, Any] = {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}
        if self.codec is not None:
            spec["codec"] = self.codec
        return spec


@dataclass
class Encoded:
    """A compressed buffer of a parsed request, checked but not yet decoded."""

    index: int  # its place in the header's "buffers"
    spec: BufferSpec
    frame: Any


@dataclass
class Request:
    id: str
    op: str
    args: dict[str, Any]
    buffers: dict[str, np.ndarray] = field(default_factory=dict)
    accept: tuple[str, ...] = ()  # codecs the client decodes, in its order of preference
    # Compressed buffers left for `decode` (parse_request(..., decode=False)): decompressing
    # a large canvas takes tens of milliseconds, which the daemon spends off its socket loop.
    encoded: list[Encoded] = field(default_factory=list)
    names: tuple[str, ...] = ()  # every buffer's name, in the header's order

    def decode(self) -> None:
        """Decompress the `encoded` buffers into `buffers`, in declared order (BadRequest)."""
        if not self.encoded:
            return
        done = {e.spec.name: _to_array(e.index, e.spec, e.frame, self.id) for e in self.encoded}
        merged = {**self.buffers, **done}
        self.buffers = {n: merged[n] for n in self.names or merged}
        self.encoded = []


def _reject_constant(name: str) -> float:
    # json.loads accepts NaN/Infinity by default; the protocol does not.
    raise ValueError(f"non-finite number {name} is not allowed")


def _loads(data: bytes) -> Any:
    return json.loads(data.decode("utf-8"), parse_constant=_reject_constant)


def dumps(obj: Any) -> bytes:
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode("utf-8")


def peek_id(frame0: bytes) -> str | None:
    """Best effort: the request id of a message we are about to reject."""
    try:
        obj = _loads(frame0)
    except Exception:
        return None
    if isinstance(obj, dict) and isinstance(obj.get("id"), str):
        return obj["id"][:128]
    return None


def _parse_buffer_spec(i: int, spec: Any, limits: Limits, rid: str) -> BufferSpec:
    where = f"buffers[{i}]"
    if not isinstance(spec, dict):
        raise BadRequest(f"{where} must be an object with name, dtype and shape", rid)
    name = spec.get("name")
    if not isinstance(name, str) or not name or len(name) > 64:
        raise BadRequest(f"{where}.name must be a non-empty string of at most 64 characters", rid)
    dtype = spec.get("dtype")
    if not isinstance(dtype, str) or dtype not in DTYPES:  # a list would not even hash
        raise BadRequest(f"{where}.dtype must be one of {sorted(DTYPES)}, got {dtype!r}", rid)
    shape = spec.get("shape")
    if (
        not isinstance(shape, list)
        or len(shape) != 3
        or not all(isinstance(s, int) and not isinstance(s, bool) for s in shape)
    ):
        raise BadRequest(f"{where}.shape must be a list of three integers [H, W, C]", rid)
    h, w, c = shape
    if h < 1 or w < 1 or c < 1:
        raise BadRequest(f"{where}.shape must be positive, got {shape}", rid)
    # Checked on the declared numbers, before anything is allocated.
    if h * w > limits.max_pixels:
        raise TooLarge(
            f"{where} has {h}x{w} = {h * w} pixels; the limit is {limits.max_pixels} "
            "(start the daemon with a larger --max-pixels, or tile the image)",
            rid,
        )
    if c > limits.max_channels:
        raise BadRequest(f"{where}.shape has {c} channels; at most {limits.max_channels}", rid)
    codec = spec.get("codec")
    if codec is not None:
        try:
            check_codec(codec if isinstance(codec, str) else repr(codec))
        except ValueError as exc:
            raise BadRequest(
                f"{where} ({name!r}).codec: {exc} (leave it out for raw bytes)", rid
            ) from None
    return BufferSpec(name, dtype, (h, w, c), codec)


def _parse_accept(value: Any, rid: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(c, str) for c in value):
        raise BadRequest(
            f'field "accept" must be a list of codec names (known: {", ".join(CODECS)})', rid
        )
    return tuple(value[:16])  # names we do not know are skipped, not refused


def parse_request(frames: list[Any], limits: Limits, decode: bool = True) -> Request:
    """Validate a request's frames (bytes or memoryviews) and return it, or raise ProtocolError.

    Buffers are zero-copy, read-only views of the received frames. With ``decode=False``,
    compressed buffers are checked (declared size, limits) but left in ``Request.encoded``
    for ``Request.decode``, which raises the same errors a full parse would."""
    if not frames:
        raise BadRequest("empty message: frame 0 must be a JSON header")
    frame0 = bytes(frames[0])
    if len(frame0) > limits.max_header_bytes:
        raise TooLarge(f"frame 0 is {len(frame0)} bytes; the limit is {limits.max_header_bytes}")
    try:
        header = _loads(frame0)
    except UnicodeDecodeError:
        raise BadRequest("frame 0 is not UTF-8 text; it must be a JSON object") from None
    except ValueError as exc:
        raise BadRequest(f"frame 0 is not valid JSON ({exc}); it must be a JSON object") from None
    except RecursionError:
        raise BadRequest("frame 0 is nested too deeply") from None
    if not isinstance(header, dict):
        raise BadRequest(f"frame 0 must be a JSON object, got {type(header).__name__}")

    rid = header.get("id")
    if not isinstance(rid, str) or not rid or len(rid) > limits.max_id_length:
        raise BadRequest(
            f'field "id" must be a non-empty string of at most {limits.max_id_length} characters',
            rid[: limits.max_id_length] if isinstance(rid, str) else None,
        )
    version = header.get("dhi")
    if version != PROTOCOL or isinstance(version, bool):
        raise BadRequest(
            f'field "dhi" must be the protocol number {PROTOCOL}, got {version!r}', rid
        )
    op = header.get("op")
    if not isinstance(op, str) or not op:
        raise BadRequest('field "op" must be a non-empty string naming an operation', rid)
    args = header.get("args", {})
    if not isinstance(args, dict):
        raise BadRequest('field "args" must be a JSON object', rid)
    specs_json = header.get("buffers", [])
    if not isinstance(specs_json, list):
        raise BadRequest('field "buffers" must be a list of buffer declarations', rid)
    if len(specs_json) > limits.max_buffers:
        raise BadRequest(f"{len(specs_json)} buffers declared; at most {limits.max_buffers}", rid)
    specs = [_parse_buffer_spec(i, s, limits, rid) for i, s in enumerate(specs_json)]
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise BadRequest("buffer names must be unique", rid)
    total = sum(s.nbytes for s in specs)
    if total > limits.max_message_bytes:
        raise TooLarge(
            f"the declared buffers total {total} bytes; the limit is {limits.max_message_bytes}",
            rid,
        )
    data = frames[1:]
    if len(data) != len(specs):
        raise BadRequest(
            f"{len(specs)} buffers declared but {len(data)} data frames follow frame 0", rid
        )
    accept = _parse_accept(header["accept"], rid) if "accept" in header else ()
    req = Request(id=rid, op=op, args=args, accept=accept, names=tuple(names))
    for i, (spec, raw) in enumerate(zip(specs, data, strict=True)):
        if spec.codec is not None and not decode:
            req.encoded.append(Encoded(i, spec, raw))
        else:
            req.buffers[spec.name] = _to_array(i, spec, raw, rid)
    return req


def _to_array(i: int, spec: BufferSpec, raw: Any, rid: str) -> np.ndarray:
    """Buffer `i` of a request as a read-only array (decompressed first if it has a codec)."""
    if spec.codec is not None:
        where = f"buffers[{i}] ({spec.name!r}, {spec.codec})"
        raw = decompress_frame(spec.codec, raw, spec.nbytes, where, rid)
        raw.flags.writeable = False  # like a received frame: handlers must not write
    elif memoryview(raw).nbytes != spec.nbytes:
        raise BadRequest(
            f"buffers[{i}] ({spec.name!r}) declares shape {list(spec.shape)} {spec.dtype} "
            f"= {spec.nbytes} bytes, but its frame holds {memoryview(raw).nbytes} bytes",
            rid,
        )
    arr = np.frombuffer(raw, dtype=DTYPES[spec.dtype]).reshape(spec.shape)
    if spec.dtype == "float32" and not np.isfinite(arr).all():
        raise BadRequest(f"buffers[{i}] ({spec.name!r}) holds NaN or infinite values", rid)
    return arr


def encode_buffers(
    buffers: list[tuple[str, np.ndarray]], codec: str | None = None
) -> tuple[list[dict], list[Any]]:
    """Buffer declarations and frames: zero-copy memoryviews of contiguous arrays, or, with a
    codec, compressed bytes where that pays (`pack_frame`)."""
    check_codec(codec)
    specs: list[dict] = []
    frames: list[Any] = []
    for name, arr in buffers:
        arr = np.asarray(arr)
        if arr.ndim == 2:
            arr = arr[:, :, None]
        if arr.dtype not in (np.uint8, np.float32):
            raise TypeError(f"buffer {name!r} must be uint8 or float32, not {arr.dtype}")
        if arr.ndim != 3:
            raise TypeError(f"buffer {name!r} must be H x W x C, got shape {arr.shape}")
        frame, used = pack_frame(
            codec, str(arr.dtype), memoryview(np.ascontiguousarray(arr)).cast("B")
        )
        specs.append(BufferSpec(name, str(arr.dtype), tuple(arr.shape), used).as_json())
        frames.append(frame)
    return specs, frames


def build_request(
    rid: str,
    op: str,
    args: dict | None = None,
    buffers: list[tuple[str, np.ndarray]] = (),
    codec: str | None = None,
    accept: tuple[str, ...] | list[str] = (),
) -> list[Any]:
    """A request; `codec` compresses its buffers, `accept` asks for compressed results."""
    specs, frames = encode_buffers(list(buffers), codec)
    header = {"dhi": PROTOCOL, "id": rid, "op": op, "args": args or {}, "buffers": specs}
    if accept:
        header["accept"] = list(accept)
    return [dumps(header), *frames]


def build_progress(rid: str, fraction: float, stage: str) -> list[bytes]:
    fraction = min(1.0, max(0.0, float(fraction))) if math.isfinite(fraction) else 0.0
    return [
        dumps(
            {"dhi": PROTOCOL, "id": rid, "event": "progress", "fraction": fraction, "stage": stage}
        )
    ]


def build_result(rid: str, result: dict, buffers: list[tuple[str, np.ndarray]] = ()) -> list[bytes]:
    specs, frames = encode_buffers(list(buffers))
    header = {"dhi": PROTOCOL, "id": rid, "event": "result", "result": result, "buffers": specs}
    return [dumps(header), *frames]


def compress_reply(frames: list[Any], codec: str | None) -> list[Any]:
    """A built reply with its raw uint8 buffers compressed (the daemon, for a request that
    sent `accept`); anything else (progress, errors, no codec) is returned as it is."""
    if codec is None or len(frames) < 2:
        return frames
    try:
        header = _loads(bytes(frames[0]))
    except ValueError:  # not ours to judge here: forward it as it is
        return frames
    specs = header.get("buffers") or []
    if header.get("event") != "result" or len(specs) != len(frames) - 1:
        return frames
    out: list[Any] = [None]
    for spec, frame in zip(specs, frames[1:], strict=True):
        if spec.get("codec") is None:
            frame, used = pack_frame(codec, spec.get("dtype"), frame)
            if used is not None:
                spec["codec"] = used
        out.append(frame)
    out[0] = dumps(header)
    return out


def build_error(rid: str | None, code: str, message: str) -> list[bytes]:
    return [
        dumps(
            {
                "dhi": PROTOCOL,
                "id": rid,
                "event": "error",
                "error": {"code": code, "message": message},
            }
        )
    ]


def parse_reply(frames: list[Any]) -> tuple[dict, dict[str, np.ndarray]]:
    """Client side: the header of a reply and its decoded buffers (zero-copy when raw).

    A compressed buffer is decoded with the same bounds as a request's (BadRequest)."""
    header = _loads(bytes(frames[0]))
    buffers: dict[str, np.ndarray] = {}
    for i, (spec, raw) in enumerate(zip(header.get("buffers", []), frames[1:], strict=False)):
        dtype = DTYPES[spec["dtype"]]
        codec = spec.get("codec")
        if codec is not None:
            nbytes = int(math.prod(spec["shape"])) * dtype.itemsize
            where = f"reply buffers[{i}] ({spec['name']!r}, {codec})"
            raw = decompress_frame(codec, raw, nbytes, where, header.get("id"))
        arr = np.frombuffer(raw, dtype=dtype).reshape(spec["shape"])
        buffers[spec["name"]] = arr
    return header, buffers
