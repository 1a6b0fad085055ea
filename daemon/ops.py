"""The operation registry: name -> (summary, handler).

Feature modules register their operations with `@register(...)`; the server
imports the modules listed in OP_MODULES and knows nothing else about them.

A handler receives a `Job` and returns a `Result`. It validates its own
arguments with the `arg_*` helpers, which raise `BadInput` naming the field and
what was expected. Long handlers call `job.progress(...)`, which also raises
`Cancelled` once the job has been cancelled, so cancelling needs no extra code.
"""

from __future__ import annotations

import importlib
import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from daemon.protocol import BadInput, Cancelled

log = logging.getLogger("dhi.ops")

# Modules whose import registers operations. Each feature adds its own line.
OP_MODULES: list[str] = [
    "daemon.core_ops",
    "daemon.settings_ops",
    "daemon.hatch.ops",
    "daemon.studio_ops",
    "daemon.hatch.gnomon_ops",
    "daemon.plot.ops",
    "daemon.vector.ops",
]


@dataclass
class Result:
    result: dict[str, Any]
    buffers: list[tuple[str, np.ndarray]] = field(default_factory=list)


class Job:
    """One running request, as a handler sees it."""

    def __init__(
        self,
        rid: str,
        op: str,
        args: dict[str, Any],
        buffers: dict[str, np.ndarray],
        client: bytes = b"",
        emit_progress: Callable[[float, str], None] | None = None,
        context: Any = None,
    ) -> None:
        self.id = rid
        self.op = op
        self.args = args
        self.buffers = buffers
        self.client = client
        self.context = context  # the server (or None in-process): limits, models, settings
        self._emit = emit_progress
        self._cancel = threading.Event()
        self.cancel_reason = "the job was cancelled"

    def cancel(self, reason: str = "the job was cancelled") -> None:
        self.cancel_reason = reason
        self._cancel.set()

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def check_cancelled(self) -> None:
        if self._cancel.is_set():
            raise Cancelled(self.cancel_reason, self.id)

    def wait_cancelled(self, timeout: float) -> bool:
        return self._cancel.wait(timeout)

    def progress(self, fraction: float, stage: str) -> None:
        self.check_cancelled()
        if self._emit is not None:
            self._emit(fraction, stage)


Handler = Callable[[Job], Result]


@dataclass
class Operation:
    name: str
    summary: str
    handler: Handler
    # Quick operations run on the socket loop's thread (ping, info, cancel);
    # everything else goes to the worker pool.
    inline: bool = False
    # Studio mode (daemon/workers.py): model-inference ops run in supervised worker processes,
    # where job.context is a WorkerContext (its own `state`, `device`), not the Server.
    isolate: bool = False
    # Optional batching hook (daemon/scheduler.py): `batch(jobs) -> [Result | ProtocolError]`
    # runs compatible jobs in one forward pass; `batch_key(job)` says which jobs are compatible
    # (default: the same buffer names, dtypes and shapes) and may raise BadInput.
    batch: Callable[[list[Job]], list[Any]] | None = None
    batch_key: Callable[[Job], Any] | None = None


REGISTRY: dict[str, Operation] = {}


def register(
    name: str,
    summary: str,
    inline: bool = False,
    *,
    isolate: bool = False,
    batch: Callable[[list[Job]], list[Any]] | None = None,
    batch_key: Callable[[Job], Any] | None = None,
) -> Callable[[Handler], Handler]:
    def deco(fn: Handler) -> Handler:
        if name in REGISTRY and REGISTRY[name].handler is not fn:
            raise RuntimeError(f"operation {name!r} registered twice")
        REGISTRY[name] = Operation(name, summary, fn, inline, isolate, batch, batch_key)
        return fn

    return deco


def load_all() -> dict[str, Operation]:
    """Import every op module; a module that fails to import is logged, not fatal."""
    for mod in OP_MODULES:
        try:
            importlib.import_module(mod)
        except Exception:  # noqa: BLE001 - the daemon must start whatever one feature does
            log.exception("could not load operations from %s", mod)
    return REGISTRY


# ---- argument helpers: each names the field and what was expected -------------------------


def arg_float(
    args: dict[str, Any],
    name: str,
    default: float | None = None,
    lo: float = -math.inf,
    hi: float = math.inf,
) -> float:
    value = args.get(name, default)
    if value is None:
        raise BadInput(f'argument "{name}" is required: a number in [{lo}, {hi}]')
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise BadInput(f'argument "{name}" must be a number, got {type(value).__name__}')
    value = float(value)
    if not math.isfinite(value):
        raise BadInput(f'argument "{name}" must be finite, got {value}')
    if not lo <= value <= hi:
        raise BadInput(f'argument "{name}" must be in [{lo}, {hi}], got {value}')
    return value


def arg_int(
    args: dict[str, Any], name: str, default: int | None = None, lo: int = -(2**63), hi: int = 2**63
) -> int:
    value = args.get(name, default)
    if value is None:
        raise BadInput(f'argument "{name}" is required: an integer in [{lo}, {hi}]')
    if isinstance(value, bool) or not isinstance(value, int):
        raise BadInput(f'argument "{name}" must be an integer, got {value!r}')
    if not lo <= value <= hi:
        raise BadInput(f'argument "{name}" must be in [{lo}, {hi}], got {value}')
    return value


def arg_str(
    args: dict[str, Any],
    name: str,
    default: str | None = None,
    choices: list[str] | tuple[str, ...] | None = None,
    max_len: int = 4096,
) -> str:
    value = args.get(name, default)
    if value is None:
        raise BadInput(f'argument "{name}" is required: a string')
    if not isinstance(value, str) or len(value) > max_len:
        raise BadInput(f'argument "{name}" must be a string of at most {max_len} characters')
    if choices is not None and value not in choices:
        raise BadInput(f'argument "{name}" must be one of {list(choices)}, got {value!r}')
    return value


def arg_bool(args: dict[str, Any], name: str, default: bool = False) -> bool:
    value = args.get(name, default)
    if not isinstance(value, bool):
        raise BadInput(f'argument "{name}" must be true or false, got {value!r}')
    return value


def image_buffer(
    job: Job, name: str = "image", channels: tuple[int, ...] = (1, 3, 4), dtype: type = np.uint8
) -> np.ndarray:
    """The named image buffer, checked for dtype and channel count."""
    if name not in job.buffers:
        got = sorted(job.buffers) or "none"
        raise BadInput(f'operation "{job.op}" needs a buffer named "{name}"; got {got}')
    arr = job.buffers[name]
    if arr.dtype != dtype:
        raise BadInput(f'buffer "{name}" must be {np.dtype(dtype).name}, got {arr.dtype}')
    if arr.shape[2] not in channels:
        raise BadInput(f'buffer "{name}" must have {channels} channels, got {arr.shape[2]}')
    return arr
