"""The inference device for model ops: `dhi serve --device cpu|cuda|auto`.

CPU is the default and needs no torch import to choose. On CUDA models run in fp16 and every
registered warm-up runs once at start, so the first artist's request does not pay for cuDNN
autotuning and lazy CUDA initialisation. Model ops use `prepare(model)` and `dtype()` instead
of hard-coding a device; worker processes get the device through $DHI_DEVICE.
"""

from __future__ import annotations

import functools
import logging
import os
import re
import time
from collections.abc import Callable
from typing import Any

log = logging.getLogger("dhi.device")

CHOICES = ("cpu", "cuda", "auto")
_SYNTAX = re.compile(r"^(cpu|auto|cuda(:\d{1,2})?)$")
_current = os.environ.get("DHI_DEVICE", "cpu")
_warmups: list[tuple[str, Callable[[], None]]] = []


class DeviceError(Exception):
    """A device that is unknown or absent; the message says what to use instead."""


def _cuda_missing_reason() -> str:
    import torch

    if torch.version.cuda is None:
        return f"this torch ({torch.__version__}) is the CPU-only build"
    return f"torch {torch.__version__} (CUDA {torch.version.cuda}) finds no usable GPU"


def resolve(name: str) -> str:
    """`cpu`, `cuda`, `cuda:N` or `auto` -> the device to use; DeviceError if unusable."""
    name = (name or "cpu").strip().lower()
    if not _SYNTAX.match(name):
        raise DeviceError(f"unknown device {name!r}; use one of cpu, cuda, cuda:N or auto")
    if name == "cpu":
        return "cpu"
    import torch

    available = torch.cuda.is_available()
    if name == "auto":
        if available:
            return "cuda"
        log.info("no GPU: --device auto falls back to cpu", extra={"why": _cuda_missing_reason()})
        return "cpu"
    if not available:
        raise DeviceError(
            f"--device {name} was asked for, but {_cuda_missing_reason()}. "
            "Use --device cpu, or --device auto to fall back to the CPU when no GPU is present."
        )
    index = int(name.split(":")[1]) if ":" in name else 0
    if index >= torch.cuda.device_count():
        raise DeviceError(
            f"--device {name}: there are only {torch.cuda.device_count()} CUDA devices "
            f"(cuda:0 to cuda:{torch.cuda.device_count() - 1})"
        )
    return name


def cuda_count() -> int:
    import torch

    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def set_current(device: str) -> None:
    global _current
    _current = device
    os.environ["DHI_DEVICE"] = device  # inherited by worker processes


def current() -> str:
    return _current


def is_cuda() -> bool:
    return _current.startswith("cuda")


def torch_device() -> Any:
    import torch

    return torch.device(_current)


def dtype() -> Any:
    """fp16 on CUDA (half the memory traffic, tensor cores), fp32 on CPU (fp16 is slow there)."""
    import torch

    return torch.float16 if is_cuda() else torch.float32


def precision_name(dtype: Any) -> str:
    """The short name of a torch dtype ("fp16", "bf16", "fp32"), as `info` names backends."""
    names = {"torch.float16": "fp16", "torch.bfloat16": "bf16", "torch.float32": "fp32"}
    return names.get(str(dtype), str(dtype).removeprefix("torch."))


@functools.cache
def cpu_bf16_native() -> bool:
    """True when this CPU does bfloat16 arithmetic in hardware (AMX tiles or AVX-512 BF16).
    Elsewhere oneDNN emulates bf16 and it is slower than fp32, so models keep fp32."""
    import torch

    try:
        return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())
    except (AttributeError, RuntimeError):  # a torch without these probes: assume not
        return False


def place(module: Any, where: str, dtype: Any) -> bool:
    """Move an eval-mode torch module to a device and dtype; True when it runs channels-last.

    Reduced precision on the CPU runs channels-last, the layout oneDNN's bf16 convolutions
    are fast in; everything else keeps the default layout."""
    import torch

    channels_last = where == "cpu" and dtype != torch.float32
    layout = torch.channels_last if channels_last else torch.contiguous_format
    module.to(device=torch.device(where), dtype=dtype, memory_format=layout).eval()
    return channels_last


def prepare(model: Any) -> Any:
    """Move a model to the current device and dtype, in eval mode."""
    return model.to(device=torch_device(), dtype=dtype()).eval()


def register_warmup(name: str, fn: Callable[[], None]) -> None:
    """Model ops register a small forward pass here; `warm_up()` runs them at start."""
    _warmups.append((name, fn))


def warm_up() -> dict[str, float]:
    """Run every registered warm-up once; returns milliseconds per model. Failures are logged:
    a model that cannot warm up reports itself unavailable through `info` instead."""
    out: dict[str, float] = {}
    for name, fn in _warmups:
        t0 = time.perf_counter()
        try:
            fn()
        except Exception:  # noqa: BLE001 - one model must not stop the daemon
            log.exception("warm-up failed", extra={"model": name})
            continue
        if is_cuda():
            import torch

            torch.cuda.synchronize()
        out[name] = round(1000 * (time.perf_counter() - t0), 1)
    if out:
        log.info("warm-up done", extra={"device": _current, "ms": out})
    return out


def describe() -> dict[str, Any]:
    info: dict[str, Any] = {"device": _current, "dtype": "float16" if is_cuda() else "float32"}
    if is_cuda():
        import torch

        info["gpu"] = torch.cuda.get_device_name(torch_device())
    return info
