"""Checkpoints of a segmentation run: written atomically, read with clear errors.

A checkpoint holds the model, the optimiser, the position in the data stream
(epoch, batch) and the config, so a run resumes exactly where it stopped.
Files are loaded with `weights_only=True`: a checkpoint can never run code.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch


class CheckpointError(RuntimeError):
    pass


def save(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)  # a crash mid-write never leaves a half checkpoint


def load(path: Path) -> dict[str, Any]:
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if path.stat().st_size == 0:
        raise CheckpointError(f"checkpoint {path} is empty (a crash while writing it?)")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a corrupt file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(
            f"checkpoint {path} is corrupt or not a checkpoint: {first}"
        ) from None
    if not isinstance(data, dict) or "model" not in data or "spec" not in data:
        raise CheckpointError(
            f"checkpoint {path} is not a segmentation checkpoint (no model/spec inside)"
        )
    return data
