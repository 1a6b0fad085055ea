"""One loader for every shipped model: `daemon/weights/<name>.pt` beside `<name>.json`.

The JSON model card records provenance (data, command, commit, metrics) and the
sha256 of the weights file. Loading checks the hash and uses
`torch.load(weights_only=True)`, so a weights file can never run code.
A model that fails to load is recorded as unavailable with its reason, and
`info` shows that instead of the daemon refusing to start.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

WEIGHTS_DIR = Path(os.environ.get("DHI_WEIGHTS_DIR", Path(__file__).parent / "weights"))


class WeightsError(Exception):
    pass


@dataclass
class ModelStatus:
    name: str
    variant: str
    sha256: str | None
    available: bool
    reason: str = ""
    card: dict[str, Any] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "variant": self.variant,
            "sha256": self.sha256,
            "available": self.available,
            "reason": self.reason,
        }


_STATUS: dict[str, ModelStatus] = {}
_LOCK = threading.Lock()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_card(name: str, weights_dir: Path | None = None) -> dict[str, Any]:
    card_path = (weights_dir or WEIGHTS_DIR) / f"{name}.json"
    if not card_path.exists():
        raise WeightsError(f"model card {card_path} is missing")
    try:
        return json.loads(card_path.read_text())
    except ValueError as exc:
        raise WeightsError(f"model card {card_path} is not valid JSON: {exc}") from None


def load_state(name: str, weights_dir: Path | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Return (state_dict, card) for model `name`, verifying the card's sha256."""
    import torch

    wdir = weights_dir or WEIGHTS_DIR
    path = wdir / f"{name}.pt"
    card = read_card(name, wdir)
    if not path.exists():
        raise WeightsError(
            f"weights file {path} is missing (see its model card for how to train it)"
        )
    digest = sha256_file(path)
    if card.get("sha256") and card["sha256"] != digest:
        raise WeightsError(
            f"weights file {path} has sha256 {digest[:12]}…, but its model card says "
            f"{card['sha256'][:12]}…: the file is corrupt or was replaced"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a corrupt file
        raise WeightsError(f"weights file {path} cannot be read: {exc}") from None
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    return state, card


def record(status: ModelStatus) -> None:
    with _LOCK:
        _STATUS[status.name] = status


def statuses() -> list[ModelStatus]:
    with _LOCK:
        return list(_STATUS.values())
