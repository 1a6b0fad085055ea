"""The committed SHAD3S fixture (tests/fixtures/shad3s) follows training/hatch_data/FORMAT.md."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
from PIL import Image

from blender_scripts.grammar import Composite
from daemon.hatch.gnomon import render_gnomon
from daemon.hatch.tam import TEXTURE_SETS
from training.hatch_data import manifest
from training.hatch_data.postprocess import OUTPUTS
from training.hatch_data.preview import COLUMNS, grid

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "shad3s"


def _records() -> list[dict]:
    return manifest.read_jsonl(FIXTURE / "manifest.jsonl")


def test_hatchdata_fixture_manifest_and_hashes() -> None:
    recs = _records()
    assert 30 <= len(recs) <= 40
    assert [r["id"] for r in recs] == sorted(r["id"] for r in recs)
    assert manifest.verify(FIXTURE) == []
    assert {r["subset"] for r in recs} == set(range(1, 7))
    assert {r["texture"] for r in recs} <= set(TEXTURE_SETS)
    assert "finished: yes" in (FIXTURE / "STATUS.txt").read_text()


def test_hatchdata_fixture_split_is_per_scene() -> None:
    splits: dict[tuple, set] = defaultdict(set)
    for r in _records():
        splits[(r["subset"], r["scene"])].add(r["split"])
    assert all(len(v) == 1 for v in splits.values())


def test_hatchdata_fixture_samples() -> None:
    for rec in _records():
        folder = FIXTURE / rec["path"]
        imgs = {n: np.asarray(Image.open(folder / f"{n}.png")) for n in OUTPUTS}
        for name, img in imgs.items():
            assert img.dtype == np.uint8 and img.ndim == 2 and img.shape == (128, 128), (
                rec["id"],
                name,
            )
        hi, mid, sha = (imgs[n] == 0 for n in ("hi", "mid", "sha"))
        assert (hi.astype(int) + mid + sha).max() == 1
        assert (hi | mid | sha).sum() > 50
        meta = json.loads((folder / "meta.json").read_text())
        comp = Composite.from_json(meta["csg"])
        assert comp.n_leaves <= rec["subset"] and comp.prefix == meta["csg"]["prefix"]
        assert np.array_equal(
            imgs["ill"], render_gnomon(meta["light"]["azimuth"], meta["light"]["elevation"], 128)
        )


def test_hatchdata_fixture_preview_grid() -> None:
    img = grid(FIXTURE, rows=3, cell=64)
    assert img.shape[1] == len(COLUMNS) * 68 + 4 and img.dtype == np.uint8
