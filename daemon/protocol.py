"""DHI protocol v1: parsing and building of multipart messages (see PROTOCOL.md).

Pure functions over bytes: no sockets here, so the server, the client and the
tests all share one definition of what a valid message is.
"""

from __future__ import annotations

import json
import math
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


@dataclass
class BufferSpec:
    name: str
    dtype: str
    shape: tuple[int, ...]

    @property
    def nbytes(self) -> int:
        return int(math.prod(self.shape)) * DTYPES[self.dtype].itemsize

    def as_json(self) -> dict[str, Any]:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}


@dataclass
class Request:
    id: str
    op: str
    args: dict[str, Any]
    buffers: dict[str, np.ndarray] = field(default_factory=dict)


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
    if dtype not in DTYPES:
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
    return BufferSpec(name, dtype, (h, w, c))


def parse_request(frames: list[Any], limits: Limits) -> Request:
    """Validate a request's frames (bytes or memoryviews) and return it, or raise ProtocolError.

    Buffers are zero-copy, read-only views of the received frames."""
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
    buffers: dict[str, np.ndarray] = {}
    for i, (spec, raw) in enumerate(zip(specs, data, strict=True)):
        if memoryview(raw).nbytes != spec.nbytes:
            raise BadRequest(
                f"buffers[{i}] ({spec.name!r}) declares shape {list(spec.shape)} {spec.dtype} "
                f"= {spec.nbytes} bytes, but its frame holds {memoryview(raw).nbytes} bytes",
                rid,
            )
        arr = np.frombuffer(raw, dtype=DTYPES[spec.dtype]).reshape(spec.shape)
        if spec.dtype == "float32" and not np.isfinite(arr).all():
            raise BadRequest(f"buffers[{i}] ({spec.name!r}) holds NaN or infinite values", rid)
        buffers[spec.name] = arr
    return Request(id=rid, op=op, args=args, buffers=buffers)


def encode_buffers(buffers: list[tuple[str, np.ndarray]]) -> tuple[list[dict], list[Any]]:
    """Buffer declarations and zero-copy frames (memoryviews of contiguous arrays)."""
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
        specs.append(BufferSpec(name, str(arr.dtype), tuple(arr.shape)).as_json())
        frames.append(memoryview(np.ascontiguousarray(arr)).cast("B"))
    return specs, frames


def build_request(
    rid: str, op: str, args: dict | None = None, buffers: list[tuple[str, np.ndarray]] = ()
) -> list[Any]:
    specs, frames = encode_buffers(list(buffers))
    header = {"dhi": PROTOCOL, "id": rid, "op": op, "args": args or {}, "buffers": specs}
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
    """Client side: the header of a reply and its decoded (zero-copy) buffers."""
    header = _loads(bytes(frames[0]))
    buffers: dict[str, np.ndarray] = {}
    for spec, raw in zip(header.get("buffers", []), frames[1:], strict=False):
        arr = np.frombuffer(raw, dtype=DTYPES[spec["dtype"]]).reshape(spec["shape"])
        buffers[spec["name"]] = arr
    return header, buffers
