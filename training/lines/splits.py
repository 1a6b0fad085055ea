"""Fixed, seeded train/val/test assignment of source drawings.

A drawing id (a glyph, a kanji code point, a doodle seed) is hashed, so its
split never depends on how many drawings a source has or in what order they
were listed: the held-out test split stays put when a source grows.
"""

from __future__ import annotations

import hashlib

SPLITS = ("train", "val", "test")
# Fractions of source drawings per split.
FRACTIONS = {"train": 0.8, "val": 0.1, "test": 0.1}
SPLIT_SALT = "dhi-lines-v1"


class SplitError(ValueError):
    pass


def check_split(split: str) -> str:
    if split not in SPLITS:
        raise SplitError(f"unknown split {split!r}: use one of {', '.join(SPLITS)}")
    return split


def split_of(drawing_id: str) -> str:
    """The split that a source drawing belongs to, stable across runs and machines."""
    digest = hashlib.sha256(f"{SPLIT_SALT}:{drawing_id}".encode()).digest()
    u = int.from_bytes(digest[:8], "big") / 2**64
    if u < FRACTIONS["train"]:
        return "train"
    if u < FRACTIONS["train"] + FRACTIONS["val"]:
        return "val"
    return "test"


def stable_seed(*parts: object) -> int:
    """A 63-bit seed from any tuple of printable parts (Python's hash() is salted per run)."""
    text = ":".join(str(p) for p in parts)
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big") >> 1
