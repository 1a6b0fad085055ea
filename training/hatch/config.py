"""Training configuration for the hatching models: one TOML file per setting (configs/)."""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from daemon.models.hatch_nets import VARIANTS, HatchNetConfig

CONFIG_DIR = Path(__file__).parent / "configs"


class ConfigError(ValueError):
    pass


@dataclass
class TrainConfig:
    # data
    data: str = "data/shad3s"
    split: str = "train"
    eval_split: str = "test"
    size: int = 256
    # "aligned": each sample's texture inputs are the windows its sketch was rendered from
    # (meta.json texture.offset), so L1 can learn which tone shows where; "random": an
    # independent random crop, the seed's practice (the strokes' phase is then unpredictable
    # and L1 favours blank paper wherever a tone covers less than half the pixels).
    texture_windows: str = "aligned"
    # model (HatchNetConfig fields)
    model: dict[str, Any] = field(default_factory=lambda: {"variant": "dm", "ngf": 16, "ndf": 16})
    # optimisation (pix2pix / thesis defaults)
    batch: int = 4
    lr: float = 2e-4
    beta1: float = 0.5
    beta2: float = 0.999
    lambda_l1: float = 100.0
    # Cross-entropy of the TAM head's tone probabilities against the tone map the target was
    # rendered from (0: off, the seed's losses). L1 on hatching only sees strokes: where a
    # tone's texture is blank the wrong tone costs nothing, so it says little about *which*
    # tone goes where, which is what following the light means.
    lambda_tone: float = 0.0
    gan_mode: str = "vanilla"  # "vanilla" (BCE, the seed's) or "lsgan" (least squares)
    gan: bool = True  # False: the plain L1-only U-Net
    baseline: bool = False  # also train an L1-only twin of G on the very same batches
    # schedule
    iterations: int = 10000
    max_minutes: float = 0.0  # 0: no wall-clock budget
    decay_from: float = 0.5  # linear learning-rate decay over the last half (pix2pix)
    curriculum: list[int] = field(default_factory=lambda: [1, 2, 3, 4, 5, 6])
    refresh_every: int = 200  # re-read the growing manifest every N iterations
    # logging and checkpoints
    log_every: int = 25
    sample_every: int = 500
    ckpt_every: int = 250
    ckpt_minutes: float = 5.0
    # runtime
    device: str = "auto"  # auto | cpu | cuda
    threads: int = 1
    seed: int = 0
    channels_last: bool = False

    def net(self) -> HatchNetConfig:
        return HatchNetConfig.from_dict(self.model)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"unknown config keys {unknown}; known keys: {sorted(names)}")
        cfg = cls(**d)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        try:
            net = self.net()
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"bad [model] section: {exc}") from None
        if net.variant not in VARIANTS:
            raise ConfigError(f"model.variant must be one of {VARIANTS}")
        if self.size % net.multiple:
            raise ConfigError(f"size {self.size} must be a multiple of 2**depth = {net.multiple}")
        if self.batch < 1 or self.iterations < 1:
            raise ConfigError("batch and iterations must be >= 1")
        if not self.curriculum or any(not 1 <= k <= 6 for k in self.curriculum):
            raise ConfigError("curriculum must list max solid counts in [1, 6], e.g. [1, 2, 3]")
        if self.texture_windows not in ("aligned", "random"):
            raise ConfigError('texture_windows must be "aligned" or "random"')
        if self.lambda_tone < 0 or (self.lambda_tone > 0 and net.head != "tam"):
            raise ConfigError('lambda_tone must be >= 0, and needs model.head = "tam"')
        if self.gan_mode not in ("vanilla", "lsgan"):
            raise ConfigError(f'gan_mode must be "vanilla" or "lsgan", not {self.gan_mode!r}')
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError('device must be "auto", "cpu" or "cuda"')


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """Read a TOML config (a bare name like "cpu" means configs/cpu.toml)."""
    p = Path(path)
    if not p.suffix and not p.exists():
        p = CONFIG_DIR / f"{path}.toml"
    if not p.exists():
        known = sorted(x.stem for x in CONFIG_DIR.glob("*.toml"))
        raise ConfigError(f"config {path} not found (bundled configs: {known})")
    try:
        d = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p} is not valid TOML: {exc}") from None
    for k, v in (overrides or {}).items():
        if k == "variant":
            d.setdefault("model", {})["variant"] = v
        else:
            d[k] = v
    return TrainConfig.from_dict(d)
