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

from training.checkpoints import CheckpointError, read

__all__ = ["CheckpointError", "load", "save"]


def save(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)  # a crash mid-write never leaves a half checkpoint


def load(path: Path) -> dict[str, Any]:
    return read(path, "segmentation", ("model", "spec"), weights_only=True)
