"""ONNX copies of the shipped models, exported once and run by ONNX Runtime on the CPU.

A copy is traced from the loaded weights the first time a model is used and cached under
``$DHI_CACHE_DIR`` (default ``~/.cache/dhi``), named by the weights' sha256, so a new model
file never reuses a stale graph. Export writes to a temporary file and renames it, so a crash
mid-export never leaves a half-written graph that a later start would load.
"""

from __future__ import annotations

import importlib.util
import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

OPSET = 17
log = logging.getLogger("dhi.backend")


def cache_dir() -> Path:
    return Path(os.environ.get("DHI_CACHE_DIR") or Path.home() / ".cache" / "dhi")


def cached_path(name: str, sha256: str | None, tag: str = "") -> Path:
    digest = str(sha256 or "unhashed")[:16]
    return cache_dir() / f"{name}-{digest}-opset{OPSET}{'-' + tag if tag else ''}.onnx"


def ensure_exported(path: Path, export: Callable[[Path], Any]) -> Path:
    """``path``, exporting it with ``export(tmp_path)`` first when it is not cached yet."""
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        try:
            export(tmp)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
    return path


def cpu_session(path: Path | str, threads: int) -> Any:
    """An ONNX Runtime CPU session that does not spin idle threads on a shared machine."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = max(1, threads)
    so.inter_op_num_threads = 1
    # A shared, busy CPU: spinning worker threads would steal time from everyone.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


BACKENDS = ("auto", "onnx", "torch", "bf16")


def backend_wanted(env: str, native_bf16_wins: bool = True) -> str:
    """The CPU backend a model runs on: "bf16", "onnx" or "torch", from ``$env``.

    ``auto`` (the default) picks eager torch in bfloat16 where the CPU computes bf16 in
    hardware (AMX or AVX-512 BF16: 1.5-1.8x faster than ONNX Runtime in fp32 there for the
    segmentation net, and the graphs it yields are the same, benchmarks/bench_seg.py) and
    `native_bf16_wins`, else ONNX Runtime in fp32 when it is installed, else eager torch in
    fp32. ``onnx``, ``torch`` and ``bf16`` force one. The hatching nets pass
    `native_bf16_wins=False`: they always run at their own 128² scale, where ONNX Runtime is
    the faster end to end (benchmarks/bench_hatch.py, the `hatch` pipeline rows).
    """
    from daemon import device

    want = os.environ.get(env, "auto").strip().lower()
    if want not in BACKENDS:
        log.warning("%s=%r is not one of %s; using auto", env, want, ", ".join(BACKENDS))
        want = "auto"
    if want == "torch":
        return "torch"
    if want == "bf16" or (want == "auto" and native_bf16_wins and device.cpu_bf16_native()):
        return "bf16"
    # Found, not imported: `info` asks this on the socket loop, and importing onnx (protobuf
    # and all) takes seconds on a busy machine.
    if importlib.util.find_spec("onnx") is None or importlib.util.find_spec("onnxruntime") is None:
        return "torch"
    return "onnx"


def describe_backends() -> dict[str, Any]:
    """What `info` says about how the models run: the backend each would take now, and why."""
    from daemon import device

    if device.is_cuda():
        return {"segmentation": "torch-cuda-fp16", "hatching": "torch-cuda-fp16"}
    names = {"bf16": "torch-cpu-bf16", "onnx": "onnxruntime", "torch": "torch"}
    return {
        "segmentation": names[backend_wanted("DHI_SEG_BACKEND")],
        "hatching": names[backend_wanted("DHI_HATCH_BACKEND", native_bf16_wins=False)],
        "cpu_bf16_native": device.cpu_bf16_native(),
    }
