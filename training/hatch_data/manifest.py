"""The dataset manifest: one JSON line per finished sample, with the sha256 of every file.

Each shard appends to its own `manifest.d/shard-IIII-of-NNNN.jsonl` (so machines sharing a
folder never write the same file); `manifest.jsonl` at the root is the merge of all of them,
rewritten atomically (temp file + rename), so a reader always sees a whole, sorted file.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any

from training.hatch_data.postprocess import OUTPUTS

SAMPLE_FILES = tuple(f"{name}.png" for name in OUTPUTS) + ("meta.json",)
MANIFEST = "manifest.jsonl"
SHARD_DIR = "manifest.d"


def sha256_file(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def record_for(root: Path, folder: Path) -> dict[str, Any]:
    """The manifest line of a finished sample folder (read from its meta.json and files)."""
    meta = json.loads((folder / "meta.json").read_text(encoding="utf-8"))
    return {
        "id": meta["id"],
        "subset": meta["subset"],
        "split": meta["split"],
        "path": folder.relative_to(root).as_posix(),
        "texture": meta["texture"]["name"],
        "light": {"azimuth": meta["light"]["azimuth"], "elevation": meta["light"]["elevation"]},
        "scene": meta["scene"],
        "pose": meta["pose"],
        "sha256": {name: sha256_file(folder / name) for name in SAMPLE_FILES},
    }


def shard_manifest(root: Path, shard: int, shards: int) -> Path:
    return root / SHARD_DIR / f"shard-{shard:04d}-of-{shards:04d}.jsonl"


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """Lines of a JSONL file; a torn last line (a killed writer) is skipped."""
    out = []
    if not path.exists():
        return out
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def merge(root: Path) -> int:
    """Rewrite root/manifest.jsonl from every shard manifest; returns the sample count."""
    records: dict[str, dict[str, Any]] = {}
    for part in sorted((root / SHARD_DIR).glob("shard-*.jsonl")):
        for rec in read_jsonl(part):
            if (root / rec["path"] / "meta.json").exists():
                records[rec["id"]] = rec
    tmp = root / f".{MANIFEST}.{os.getpid()}.tmp"
    try:
        with tmp.open("w", encoding="utf-8") as f:
            for key in sorted(records):
                f.write(json.dumps(records[key], sort_keys=True) + "\n")
        os.replace(tmp, root / MANIFEST)
    except OSError:
        tmp.unlink(missing_ok=True)  # a full disk: leave the old manifest, not a torn copy
        raise
    return len(records)


def write_status(root: Path, count: int, finished: bool, detail: str = "") -> None:
    tmp = root / f".STATUS.txt.{os.getpid()}.tmp"
    tmp.write_text(
        f"samples: {count}\nfinished: {'yes' if finished else 'no'}\n"
        f"updated: {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}\n"
        + (detail + "\n" if detail else ""),
        encoding="utf-8",
    )
    os.replace(tmp, root / "STATUS.txt")


def verify(root: Path) -> list[str]:
    """Problems found by re-hashing every sample listed in the manifest (empty = all good)."""
    problems = []
    for rec in read_jsonl(root / MANIFEST):
        folder = root / rec["path"]
        for name, digest in rec["sha256"].items():
            path = folder / name
            if not path.exists():
                problems.append(f"{rec['id']}: {name} is missing")
            elif sha256_file(path) != digest:
                problems.append(f"{rec['id']}: {name} does not match its sha256")
    return problems
