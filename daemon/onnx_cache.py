"""ONNX copies of the shipped models, exported once and run by ONNX Runtime on the CPU.

A copy is traced from the loaded weights the first time a model is used and cached under
``$DHI_CACHE_DIR`` (default ``~/.cache/dhi``), named by the weights' sha256, so a new model
file never reuses a stale graph. Export writes to a temporary file and renames it, so a crash
mid-export never leaves a half-written graph that a later start would load.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

OPSET = 17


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


def backend_wanted(env: str) -> str:
    """ "onnx" unless the environment variable ``env`` says "torch" (or onnx is missing)."""
    if os.environ.get(env, "auto").lower() == "torch":
        return "torch"
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError:
        return "torch"
    return "onnx"
