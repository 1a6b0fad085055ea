"""The texture catalogue, user texture folders and the TAM renderer (§4.4.3)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from daemon.hatch.tam import (
    TEXTURE_SETS,
    TextureError,
    generate_texture_set,
    load_texture_set,
    tam_render,
)


def test_hatchdata_catalogue_has_nested_sets() -> None:
    assert len(TEXTURE_SETS) >= 4
    for name in TEXTURE_SETS:
        tex = load_texture_set(name)
        assert tex.shape == (4, 256, 256) and tex.dtype == np.uint8
        means = tex.reshape(4, -1).mean(axis=1)
        assert np.all(np.diff(means) < 0), (name, means)  # light to dark
        # Nesting: every inked pixel of tone k is inked in tone k+1 as well.
        for k in range(3):
            ink = tex[k] < 128
            assert np.mean(tex[k + 1][ink] < 160) > 0.99, name


def test_hatchdata_generation_is_seeded() -> None:
    style = TEXTURE_SETS["diagonal"]
    a = generate_texture_set(style, seed=3, tile=64)
    b = generate_texture_set(style, seed=3, tile=64)
    assert np.array_equal(a, b)


def test_hatchdata_tam_render_tones() -> None:
    tex = load_texture_set("loose")
    tone = np.repeat(np.arange(6, dtype=np.uint8), 20)[None, :].repeat(40, axis=0)
    out = tam_render(tone, tex, offset=(5, 7))
    assert out.shape == tone.shape
    assert np.all(out[tone == 0] == 255) and np.all(out[tone == 5] == 0)
    # Eq. 4.1 with nesting: pixel by pixel, each tone is at most as light as the one before.
    flat = [tam_render(np.full((64, 96), k, np.uint8), tex, offset=(5, 7)) for k in range(6)]
    for k in range(1, 6):
        assert np.all(flat[k] <= flat[k - 1])
        assert flat[k].mean() < flat[k - 1].mean()
    # A user's independent scans get nested too.
    rng = np.random.default_rng(0)
    loose = rng.integers(0, 256, size=(4, 32, 32), dtype=np.uint8)
    flat = [tam_render(np.full((32, 32), k, np.uint8), loose) for k in range(1, 5)]
    assert all(np.all(flat[k] <= flat[k - 1]) for k in range(1, 4))
    with pytest.raises(ValueError, match="tone indices"):
        tam_render(np.full((4, 4), 6), tex)


def _write_set(folder: Path, sizes: list[tuple[int, int]], names: list[str] | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    names = names or [f"tone{i + 1}.png" for i in range(len(sizes))]
    for i, ((w, h), name) in enumerate(zip(sizes, names, strict=True)):
        arr = np.full((h, w), 240 - 50 * i, np.uint8)
        arr[:, ::7] = 30
        Image.fromarray(arr).save(folder / name)
    return folder


def test_hatchdata_user_folder_loads(tmp_path: Path) -> None:
    tex = load_texture_set(_write_set(tmp_path / "ok", [(100, 80)] * 4))
    assert tex.shape == (4, 80, 100)
    # Four unnamed scans are ordered by darkness.
    scans = _write_set(tmp_path / "scans", [(64, 64)] * 4, ["d.png", "a.png", "c.png", "b.png"])
    tex = load_texture_set(scans)
    assert list(tex.reshape(4, -1).mean(axis=1)) == sorted(
        tex.reshape(4, -1).mean(axis=1), reverse=True
    )


def test_hatchdata_user_folder_errors(tmp_path: Path) -> None:
    with pytest.raises(TextureError, match="neither a catalogue set"):
        load_texture_set(tmp_path / "missing")
    with pytest.raises(TextureError, match="it has 3 image"):
        load_texture_set(_write_set(tmp_path / "three", [(64, 64)] * 3))
    with pytest.raises(TextureError, match="same size"):
        load_texture_set(_write_set(tmp_path / "sizes", [(64, 64)] * 3 + [(80, 64)]))
    with pytest.raises(TextureError, match="each side"):
        load_texture_set(_write_set(tmp_path / "tiny", [(16, 16)] * 4))
    with pytest.raises(TextureError, match="each side"):
        load_texture_set(_write_set(tmp_path / "huge", [(4100, 40)] * 4))
    bad = _write_set(tmp_path / "notimg", [(64, 64)] * 4)
    (bad / "tone2.png").write_text("not a png")
    with pytest.raises(TextureError, match="tone2.png"):
        load_texture_set(bad)
    order = _write_set(
        tmp_path / "order", [(64, 64)] * 4, ["tone1.png", "tone3.png", "tone2.png", "tone4.png"]
    )
    with pytest.raises(TextureError, match="light to dark"):
        load_texture_set(order)
    f = tmp_path / "file.png"
    f.write_bytes(b"x")
    with pytest.raises(TextureError, match="is a file"):
        load_texture_set(f)
