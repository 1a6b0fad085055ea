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

__all__ = ["CheckpointError", "load", "load_init", "save"]


def save(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)  # a crash mid-write never leaves a half checkpoint


def load(path: Path) -> dict[str, Any]:
    return read(path, "segmentation", ("model", "spec"), weights_only=True)


def load_init(path: Path) -> dict[str, Any]:
    """What a run fine-tunes from: another run's checkpoint, or shipped weights (a state dict
    beside its model card, such as daemon/weights/seg.pt), so that a clean checkout can go on
    training the shipped model. Shipped weights hold no class weights: the run estimates them
    again from the same fixed batch (`train.estimate_omega`), and ``shipped`` holds the card."""
    path = Path(path)
    if path.with_suffix(".json").exists() and path.suffix == ".pt":
        from daemon.vector.segment import WeightsError, load_net

        try:
            model, spec, card = load_net(path.stem, path.parent)
        except WeightsError as exc:
            raise CheckpointError(f"shipped weights {path}: {exc}") from None
        return {"model": model.state_dict(), "spec": spec.as_json(), "shipped": card}
    return load(path)
