"""The SHAD3S training set as the hatching models see it (thesis §4.4, §4.6).

Reads the data format of `training/hatch_data/FORMAT.md`: a root with `manifest.jsonl`
(one JSON object per sample: id, subset, split, path, texture, light, sha256) and one
folder per sample holding 8-bit grey PNGs (cnt, ill, hi, mid, sha, shw, dif, sk).

A sample becomes the model's inputs: contour, illumination hint, and a random crop of
each of the four tone textures of its texture set (the seed's code stacks four), all
scaled to [-1, 1] with white = +1; the targets are the sketch and, for the split
model, the four illumination masks. The manifest grows while the synthesis runs, so
`refresh()` re-reads it; the progressive curriculum (§4.7.1) picks subsets by their
maximum solid count.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from daemon.hatch.infer import TAM_REFERENCE_SIZE, scale_texture, texture_window, to_unit
from daemon.models.hatch_nets import MASKS

log = logging.getLogger("dhi.train.hatch")

INPUT_FILES = ("cnt", "ill")
TARGET_FILES = ("sk",)
TONE_IGNORE = 255  # tone label of contour pixels: the ink is drawn on top, whatever the tone


class DatasetError(ValueError):
    pass


@dataclass(frozen=True)
class Entry:
    id: str
    subset: int
    split: str
    folder: Path
    texture: str
    light: dict


def read_manifest(root: Path) -> list[Entry]:
    """Every complete line of `root/manifest.jsonl` (a half-written last line is skipped)."""
    path = root / "manifest.jsonl"
    if not path.exists():
        raise DatasetError(f"{path} is missing: is {root} a SHAD3S data root?")
    entries = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            entries.append(
                Entry(
                    id=str(rec["id"]),
                    subset=int(rec["subset"]),
                    split=str(rec["split"]),
                    folder=root / rec["path"],
                    texture=str(rec["texture"]),
                    light=dict(rec.get("light") or {}),
                )
            )
        except (ValueError, KeyError, TypeError) as exc:
            log.warning("manifest %s line %d skipped: %s", path, n, exc)
    return entries


def read_grey(path: Path, size: int | None) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise DatasetError(f"{path} is missing or not a readable PNG")
    if size is not None and img.shape != (size, size):
        interp = cv2.INTER_AREA if img.shape[0] > size else cv2.INTER_LINEAR
        img = cv2.resize(img, (size, size), interpolation=interp)
    return img


class TextureCache:
    """Texture sets by name, loaded once through `daemon.hatch.tam` and scaled as the
    synthesis scaled them: drawn for 256-pixel frames, resized with the frame size."""

    def __init__(self, size: int = TAM_REFERENCE_SIZE) -> None:
        self.scale = size / TAM_REFERENCE_SIZE
        self._sets: dict[str, np.ndarray] = {}

    def get(self, name: str) -> np.ndarray:
        if name not in self._sets:
            from daemon.hatch.tam import load_texture_set

            tex = scale_texture(np.asarray(load_texture_set(name), np.uint8), self.scale)
            self._sets[name] = np.ascontiguousarray(tex)
        return self._sets[name]


class Shad3sDataset:
    """Random access to (inputs, targets) arrays for one split of a SHAD3S root."""

    def __init__(
        self,
        root: Path,
        split: str = "train",
        size: int = 256,
        masks: bool = False,
        subsets: tuple[int, ...] | None = None,
        seed: int = 0,
        texture_windows: str = "aligned",
        tones: bool = False,
    ) -> None:
        self.root = Path(root)
        self.split = split
        self.size = size
        self.masks = masks
        self.tones = tones
        self.subsets = subsets
        if texture_windows not in ("aligned", "random"):
            raise DatasetError('texture_windows must be "aligned" or "random"')
        self.texture_windows = texture_windows
        self.rng = np.random.default_rng(seed)
        self.textures = TextureCache(size)
        self.entries: list[Entry] = []
        self.refresh()

    def refresh(self) -> int:
        """Re-read the manifest (the synthesis may still be adding samples)."""
        entries = [e for e in read_manifest(self.root) if e.split == self.split]
        if self.subsets is not None:
            entries = [e for e in entries if e.subset in self.subsets]
        self.entries = entries
        return len(entries)

    def available_subsets(self) -> list[int]:
        return sorted({e.subset for e in self.entries})

    def indices_upto(self, max_solids: int) -> np.ndarray:
        """Indices of samples whose subset allows at most `max_solids` solids."""
        return np.array([i for i, e in enumerate(self.entries) if e.subset <= max_solids], int)

    @staticmethod
    def meta(e: Entry) -> dict:
        try:
            return json.loads((e.folder / "meta.json").read_text())
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{e.folder}/meta.json is unreadable ({exc})") from None

    def texture_offset(self, e: Entry) -> tuple[int, int]:
        """The sketch's texture origin, in the scaled texture's pixels of this dataset's size."""
        try:
            meta = self.meta(e)
            oy, ox = meta["texture"]["offset"]
            native = int(meta.get("size", self.size))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise DatasetError(f"{e.folder}/meta.json has no texture offset ({exc})") from None
        k = self.size / native  # the same origin after resizing the sample to `size`
        return int(round(oy * k)), int(round(ox * k))

    def __len__(self) -> int:
        return len(self.entries)

    def load(self, i: int, rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
        """One sample as float32 [-1, 1] arrays: cnt, ill (1,H,W), tex (4,H,W), sk, masks."""
        e = self.entries[i]
        rng = rng or self.rng
        out = {k: to_unit(read_grey(e.folder / f"{k}.png", self.size))[None] for k in INPUT_FILES}
        out["sk"] = to_unit(read_grey(e.folder / "sk.png", self.size))[None]
        h, w = out["cnt"].shape[1:]
        tex_set = self.textures.get(e.texture)
        if self.texture_windows == "aligned":
            # the window the renderer tiled the sketch's texture from (meta.json texture.offset)
            offset = self.texture_offset(e)
            tex = texture_window(tex_set, h, w, np.random.default_rng(0), origin=offset)
        else:
            tex = texture_window(tex_set, h, w, rng)
        out["tex"] = to_unit(tex)
        if self.masks:
            out["masks"] = np.stack(
                [to_unit(read_grey(e.folder / f"{m}.png", self.size)) for m in MASKS]
            )
        if self.tones:
            out["tones"] = self.tone_labels(e)
        return out

    def tone_labels(self, e: Entry) -> np.ndarray:
        """The six-tone index map the sketch was rendered from (H x W int64, 0 paper .. 4
        the darkest texture; TONE_IGNORE under the contour), rebuilt with the synthesis's own
        `tone_map` from the stored masks and the diffuse render: the highlight's paper core
        (N·L >= the white breakpoint) is the one tone no mask holds."""
        from daemon.hatch.gnomon import tone
        from training.hatch_data.postprocess import Breakpoints, tone_map

        meta = self.meta(e)
        variant = meta.get("variant", {})
        white = float(meta.get("breakpoints", {}).get("white", Breakpoints().white))
        m = {k: read_grey(e.folder / f"{k}.png", self.size) < 128 for k in MASKS}
        m["obj"] = m["hi"] | m["mid"] | m["sha"]
        dif = read_grey(e.folder / "dif.png", self.size)
        m["white"] = m["hi"] & (dif >= tone(np.float32(white)))
        t = tone_map(m, variant.get("background", "white"), bool(variant.get("shadows", True)))
        t[read_grey(e.folder / "cnt.png", self.size) < 128] = TONE_IGNORE
        return t.astype(np.int64)

    def batch(self, indices: np.ndarray | list[int]) -> dict[str, np.ndarray]:
        items = []
        for i in indices:
            try:
                items.append(self.load(int(i)))
            except DatasetError as exc:  # a sample still being written, or damaged
                log.warning("sample %s skipped: %s", self.entries[int(i)].id, exc)
        if not items:
            raise DatasetError("no readable samples in this batch")
        return {k: np.stack([it[k] for it in items]) for k in items[0]}
