"""Datasets of labelled line drawings for the segmentation net, generated on the fly.

Item i of epoch e is a pure function of (split, e, i, seed): its source cycles
through the configured sources, its drawing index and augmentation follow from
the tuple, so a run is reproducible and a DistributedSampler can shard it.
Training items are random crops (the net is fully convolutional), centred on
ink most of the time so that crops are rarely blank.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from training.lines.augment import USUAL, HardLooks
from training.lines.sample import SOURCES, LineSample, make_sample
from training.lines.splits import check_split, stable_seed


class DataConfigError(ValueError):
    pass


def check_sources(sources: Sequence[str]) -> tuple[str, ...]:
    if not sources:
        raise DataConfigError("data.sources is empty: list at least one of " + ", ".join(SOURCES))
    bad = [s for s in sources if s not in SOURCES]
    if bad:
        raise DataConfigError(f"unknown line source(s) {bad}: use {', '.join(SOURCES)}")
    return tuple(sources)


def drawing_index(source: str, epoch: int, i: int, length: int) -> int:
    """Every epoch draws new drawings; the finite kanji set wraps around (modulo its size),
    so over enough epochs every training kanji is seen, each time with new augmentation."""
    return epoch * length + i


class LinesDataset(Dataset):
    def __init__(
        self,
        split: str,
        length: int,
        sources: Sequence[str] = SOURCES,
        size: int = 256,
        crop: int | None = None,
        seed: int = 0,
        augment: bool = True,
        crops_per_sample: int = 1,
        looks: HardLooks = USUAL,
    ) -> None:
        check_split(split)
        if crops_per_sample < 1:
            raise DataConfigError(f"crops_per_sample is {crops_per_sample}: it must be at least 1")
        if length < 1:
            raise DataConfigError(f"the {split} split has {length} samples: it needs at least 1")
        if crop is not None and not 16 <= crop <= size:
            raise DataConfigError(f"crop {crop} must lie between 16 and the canvas size {size}")
        self.split, self.length, self.sources = split, length, check_sources(sources)
        self.size, self.crop, self.seed, self.augment = size, crop, seed, augment
        self.epoch = 0
        self.crops_per_sample = crops_per_sample
        self.looks = looks
        self._last: tuple[tuple[int, int], LineSample] | None = None  # per worker process

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.length

    def sample(self, i: int) -> LineSample:
        source = self.sources[i % len(self.sources)]
        index = drawing_index(source, self.epoch, i // len(self.sources), self.length)
        return make_sample(
            source,
            self.split,
            index,
            self.size,
            augment=self.augment,
            seed=self.seed + self.epoch,
            looks=self.looks,
        )

    def _drawing(self, i: int) -> LineSample:
        """Item i's drawing: items come in runs of crops_per_sample cut from one drawing."""
        key = (self.epoch, i // self.crops_per_sample)
        if self._last is None or self._last[0] != key:
            self._last = (key, self.sample(key[1]))
        return self._last[1]

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        s = self._drawing(i)
        image, labels = s.image, s.labels
        if self.crop is not None and self.crop < self.size:
            rng = np.random.default_rng(stable_seed("crop", self.split, self.epoch, i, self.seed))
            c = self.crop
            ys, xs = np.nonzero(labels)
            if len(ys) and rng.random() < 0.85:
                k = int(rng.integers(len(ys)))
                y0 = int(
                    np.clip(ys[k] - c // 2 + rng.integers(-c // 4, c // 4 + 1), 0, self.size - c)
                )
                x0 = int(
                    np.clip(xs[k] - c // 2 + rng.integers(-c // 4, c // 4 + 1), 0, self.size - c)
                )
            else:
                y0, x0 = (int(v) for v in rng.integers(0, self.size - c + 1, 2))
            image = image[y0 : y0 + c, x0 : x0 + c]
            labels = labels[y0 : y0 + c, x0 : x0 + c]
        return torch.from_numpy(np.ascontiguousarray(image)), torch.from_numpy(
            np.ascontiguousarray(labels).astype(np.int64)
        )


def fixed_set(
    split: str,
    per_source: int,
    sources: Sequence[str],
    size: int = 256,
    seed: int = 1234,
    looks: HardLooks = USUAL,
) -> list[LineSample]:
    """A fixed list of whole samples (validation / test): same images every time."""
    check_sources(sources)
    if per_source < 1:
        raise DataConfigError(
            f"the {split} set needs at least 1 sample per source, not {per_source}"
        )
    return [
        make_sample(src, split, i, size, augment=True, seed=seed, looks=looks)
        for src in sources
        for i in range(per_source)
    ]
