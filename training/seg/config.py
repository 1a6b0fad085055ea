"""Training configs for the segmentation net: one TOML file per run (training/seg/configs/).

Every field has a default here, so a config lists only what it changes; an
unknown key or a value of the wrong type is an error naming the key, because
a typo that silently trains the wrong net wastes an hour of CPU.
"""

from __future__ import annotations

import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from daemon.models.seg_unet import NetConfigError, NetSpec
from training.seg.losses import LOSSES


class ConfigError(ValueError):
    pass


@dataclass
class RunConfig:
    name: str = "seg"
    out: str = "data/runs/seg/default"  # relative to the working directory
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda
    threads: int = 1  # torch CPU threads (the machine is shared)
    max_minutes: float = 0.0  # wall-clock budget; 0 = none
    checkpoint_minutes: float = 3.0
    log_every: int = 20
    val_every: int = 200
    # Fine-tune: start a new run from this checkpoint's weights (and its class weights),
    # with a fresh optimiser and schedule. Ignored when run.out already holds last.pt.
    init_from: str = ""
    # "bf16": forward passes under torch.autocast in bfloat16 (the weights, the optimiser and
    # the loss stay fp32). On a CPU with bf16 in hardware a step takes about half the time
    # (benchmarks/bench_train_step.py), and the daemon reads with bf16 there anyway.
    amp: str = "off"  # off | bf16
    # With amp = "bf16": the share of the schedule (its time or steps, as the learning rate
    # reads it) after which the forward passes run in fp32. The ninth leg, bf16 throughout,
    # collapsed late on every look; the tenth, fp32 from halfway, held its usual and faint
    # looks (lamp-lit pages drifted in both: docs/segmentation.md, "Session 17").
    amp_until: float = 1.0


# Validation looks (data.val_looks) as (faint_ink, uneven_light) shares of training.lines.HardLooks.
VAL_LOOKS: dict[str, tuple[float, float]] = {
    "usual": (0.0, 0.0),
    "faint": (1.0, 0.0),
    "lit": (0.0, 1.0),
}


@dataclass
class DataConfig:
    sources: list[str] = field(default_factory=lambda: ["hershey", "kanjivg", "doodle"])
    size: int = 256
    crop: int = 128
    epoch_size: int = 4096
    val_per_source: int = 16
    workers: int = 1
    # Crops cut from each generated 256² drawing: drawing it costs about as much as a
    # training step on one crop, so reusing it for several crops speeds training up.
    crops_per_sample: int = 1
    freq_samples: int = 64  # samples used to estimate class frequencies (Eq. 3.2)
    # Share of training drawings in faint ink (a light pencil; training/lines/augment.py
    # FAINT_INK). Validation and test keep the usual scans.
    faint_ink: float = 0.0
    # Share photographed under a lamp and then levelled as the daemon levels a page.
    uneven_light: float = 0.0
    # The looks validation reads, val_per_source drawings per source each: "usual" scans,
    # "faint" ink, "lit" (lamp-lit, then levelled). The best checkpoint is the best mean of
    # their mIoUs, so a leg trained on hard looks is also judged on them.
    val_looks: list[str] = field(default_factory=lambda: ["usual"])


@dataclass
class OptimConfig:
    name: str = "adam"  # adam | rmsprop
    lr: float = 2e-3
    alpha: float = 0.9  # RMSProp decay (the seed's beta)
    weight_decay: float = 0.0
    batch: int = 8
    steps: int = 2000
    warmup: int = 50
    schedule: str = "cosine"  # cosine | cosine-time | constant
    clip: float = 1.0
    # Decay of an exponential moving average of the weights (0 = off). With it, validation,
    # best.pt and the export use the average: single checkpoints of a fine-tune swing by
    # points of mIoU from one reading to the next (docs/segmentation.md, the fourth leg).
    ema: float = 0.0


@dataclass
class LossConfig:
    kind: str = "mwx"


@dataclass
class TrainConfig:
    run: RunConfig = field(default_factory=RunConfig)
    net: NetSpec = field(default_factory=NetSpec)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)

    def as_json(self) -> dict[str, Any]:
        return {
            "run": asdict(self.run),
            "net": self.net.as_json(),
            "data": asdict(self.data),
            "optim": asdict(self.optim),
            "loss": asdict(self.loss),
        }


def _build(cls: type, section: str, values: dict[str, Any]) -> Any:
    if not isinstance(values, dict):
        raise ConfigError(f"[{section}] must be a table of keys")
    known = {f.name: f for f in fields(cls)}
    for key in values:
        if key not in known:
            raise ConfigError(f"unknown key {section}.{key}: known keys are {', '.join(known)}")
    default = cls()
    kwargs = {}
    for key, value in values.items():
        want = type(getattr(default, key))
        if want is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, want) or (want is int and isinstance(value, bool)):
            raise ConfigError(
                f"{section}.{key} must be {want.__name__}, not {type(value).__name__} ({value!r})"
            )
        kwargs[key] = value
    return cls(**kwargs)


def from_dict(data: dict[str, Any]) -> TrainConfig:
    sections = {"run", "net", "data", "optim", "loss"}
    for key in data:
        if key not in sections:
            raise ConfigError(f"unknown section [{key}]: use {', '.join(sorted(sections))}")
    cfg = TrainConfig(
        run=_build(RunConfig, "run", data.get("run", {})),
        net=_build(NetSpec, "net", data.get("net", {})),
        data=_build(DataConfig, "data", data.get("data", {})),
        optim=_build(OptimConfig, "optim", data.get("optim", {})),
        loss=_build(LossConfig, "loss", data.get("loss", {})),
    )
    validate(cfg)
    return cfg


def validate(cfg: TrainConfig) -> None:
    try:
        cfg.net.check()
        # The training crops and the validation canvas must both fit the net's arithmetic.
        cfg.net.require(cfg.data.crop)
        cfg.net.require(cfg.data.size)
    except NetConfigError as exc:
        raise ConfigError(f"[net] {exc}") from None
    if cfg.loss.kind not in LOSSES:
        raise ConfigError(f"loss.kind {cfg.loss.kind!r} is unknown: use one of {', '.join(LOSSES)}")
    if cfg.optim.name not in ("adam", "rmsprop"):
        raise ConfigError(f"optim.name {cfg.optim.name!r} is unknown: use adam or rmsprop")
    if cfg.optim.schedule not in ("cosine", "cosine-time", "constant"):
        raise ConfigError(
            f"optim.schedule {cfg.optim.schedule!r} is unknown: use cosine, cosine-time or constant"
        )
    if cfg.run.amp not in ("off", "bf16"):
        raise ConfigError(f"run.amp {cfg.run.amp!r} is unknown: use off or bf16")
    if not 0.0 <= cfg.run.amp_until <= 1.0:
        raise ConfigError(
            f"run.amp_until = {cfg.run.amp_until} is a share of the schedule: use 0..1"
        )
    if cfg.run.device not in ("auto", "cpu", "cuda"):
        raise ConfigError(f"run.device {cfg.run.device!r} is unknown: use auto, cpu or cuda")
    for section, key, value, low in (
        ("optim", "lr", cfg.optim.lr, 0.0),
        ("optim", "batch", cfg.optim.batch, 1),
        ("optim", "steps", cfg.optim.steps, 1),
        ("data", "epoch_size", cfg.data.epoch_size, 1),
        ("data", "val_per_source", cfg.data.val_per_source, 1),
        ("run", "threads", cfg.run.threads, 1),
        ("run", "val_every", cfg.run.val_every, 1),
        ("run", "log_every", cfg.run.log_every, 1),
    ):
        if not value >= low or (low == 0.0 and value == 0.0):
            raise ConfigError(f"{section}.{key} = {value} is out of range (must be > 0)")
    if not 0.0 <= cfg.optim.ema < 1.0:
        raise ConfigError(
            f"optim.ema = {cfg.optim.ema} is a decay: use 0 (off) or a value in (0, 1), e.g. 0.999"
        )
    for key in ("faint_ink", "uneven_light"):
        share = getattr(cfg.data, key)
        if not 0.0 <= share <= 1.0:
            raise ConfigError(f"data.{key} = {share} is a share: it must be in [0, 1]")
    looks = cfg.data.val_looks
    unknown = [look for look in looks if not isinstance(look, str) or look not in VAL_LOOKS]
    if not looks or unknown or len(set(map(str, looks))) != len(looks):
        raise ConfigError(
            f"data.val_looks = {looks} must list distinct looks among {', '.join(VAL_LOOKS)}"
        )
    if cfg.data.workers < 0:
        raise ConfigError(f"data.workers = {cfg.data.workers} must be >= 0")
    if cfg.data.crop > cfg.data.size:
        raise ConfigError(f"data.crop {cfg.data.crop} is larger than data.size {cfg.data.size}")
    if cfg.data.epoch_size < cfg.optim.batch:
        raise ConfigError(
            f"data.epoch_size {cfg.data.epoch_size} is smaller than one batch ({cfg.optim.batch})"
        )


def load_config(path: str | Path) -> TrainConfig:
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"config file {path} does not exist (see training/seg/configs/)")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None
    return from_dict(data)
