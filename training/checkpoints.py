"""Reading training checkpoints (segmentation and hatching runs alike): a missing, empty,
corrupt or foreign file is one CheckpointError that names the file and what to do, never the
unpickler's traceback."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch


class CheckpointError(RuntimeError):
    """A training checkpoint that cannot be read; the message says which and why."""


def read(
    path: Path,
    kind: str,
    required: Sequence[str],
    *,
    weights_only: bool,
    map_location: str | torch.device = "cpu",
    hint: str = "",
) -> dict[str, Any]:
    """The checkpoint at `path` as a dict holding every key in `required`. `weights_only`
    False only for files that hold more than tensors (the hatching runs' RNG states)."""
    path = Path(path)
    tail = f"; {hint}" if hint else ""
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist{tail}")
    if path.stat().st_size == 0:
        raise CheckpointError(f"checkpoint {path} is empty (a crash while writing it?){tail}")
    try:
        data = torch.load(path, map_location=map_location, weights_only=weights_only)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a corrupt file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(
            f"checkpoint {path} is corrupt or not a checkpoint: {first}{tail}"
        ) from None
    missing = [k for k in required if not isinstance(data, dict) or k not in data]
    if missing:
        raise CheckpointError(
            f"checkpoint {path} is not a {kind} checkpoint (no {', '.join(missing)} inside){tail}"
        )
    return data
