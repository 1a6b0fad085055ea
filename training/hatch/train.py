"""Training the SHAD3S hatching CGANs (thesis Eq. 4.2-4.6) with a progressive curriculum.

One `Trainer` owns the run folder: `ckpt_last.pt` (resumable: networks, optimisers,
iteration, elapsed time, RNG), `metrics.jsonl` (one line per logged step),
`samples/iter_*.png` (periodic grids: contour | hint | prediction [| L1 baseline] |
ground truth) and `config.toml`-equivalent `config.json`.

Losses follow pix2pix/SHAD3S: vanilla GAN (BCE with logits) on a conditional 70x70
PatchGAN, plus lambda_L1 * L1 (100). `gan_mode = "lsgan"` swaps BCE for least squares
(pix2pix's --gan_mode lsgan): when D wins outright, BCE's generator term saturates and its
gradient only fights L1, while the squared error keeps pulling fakes towards "real". For SP/SE
the mask and sketch terms are summed (Eq. 4.5-4.6); the binary masks are scored with
cross-entropy on G1's logits rather than L1. With `baseline = true` an L1-only twin of the generator trains on the
very same batches, so the "GAN vs plain U-Net" comparison has an equal budget.
`lambda_tone > 0` adds a cross-entropy on the TAM head's tone probabilities against the
sample's tone map (`Shad3sDataset.tone_labels`).

`torchrun --nproc_per_node N -m training.hatch.train --config ddp` runs DDP: each rank
draws its own batches, gradients are averaged, rank 0 writes everything.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from daemon.hatch.infer import from_unit as to_uint8
from daemon.models.hatch_nets import (
    Discriminators,
    HatchNetConfig,
    build_generator,
    count_parameters,
)
from training.checkpoints import read
from training.hatch.config import TrainConfig
from training.hatch.dataset import TONE_IGNORE, Shad3sDataset

log = logging.getLogger("dhi.train.hatch")


@dataclass
class Run:
    """One generator being trained: the GAN model, or its L1-only twin."""

    name: str
    gen: nn.Module
    disc: Discriminators | None
    opt_g: torch.optim.Optimizer
    opt_d: torch.optim.Optimizer | None


def _ddp_info() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return world, rank, local


class Trainer:
    def __init__(self, cfg: TrainConfig, out: Path, data_root: Path | None = None) -> None:
        self.cfg = cfg
        self.out = Path(out)
        self.net_cfg: HatchNetConfig = cfg.net()
        self.world, self.rank, local = _ddp_info()
        if self.world > 1 and not torch.distributed.is_initialized():
            backend = "nccl" if torch.cuda.is_available() else "gloo"
            torch.distributed.init_process_group(backend)
        want_cuda = cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available())
        if want_cuda and not torch.cuda.is_available():
            raise RuntimeError("config asks for device cuda, but no CUDA GPU is visible")
        self.device = torch.device(f"cuda:{local}" if want_cuda else "cpu")
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
            torch.backends.cudnn.benchmark = True
            torch.backends.cuda.matmul.allow_tf32 = True
            torch.backends.cudnn.allow_tf32 = True
        else:
            torch.set_num_threads(max(1, cfg.threads))
        torch.manual_seed(cfg.seed + self.rank)
        self.rng = np.random.default_rng(cfg.seed + 1000 * self.rank)
        self.masks = self.net_cfg.variant != "dm"
        root = Path(data_root or cfg.data)
        self.data = Shad3sDataset(
            root,
            cfg.split,
            cfg.size,
            masks=self.masks,
            seed=cfg.seed,
            texture_windows=cfg.texture_windows,
            tones=cfg.lambda_tone > 0,
        )
        if len(self.data) == 0:
            raise RuntimeError(f"no {cfg.split!r} samples in {root}/manifest.jsonl yet")
        self.data.rng = self.rng
        self.runs: list[Run] = [self._make_run("gan" if cfg.gan else "l1", cfg.gan)]
        if cfg.baseline and cfg.gan:
            self.runs.append(self._make_run("l1", gan=False))
        self.iteration = 0
        self.elapsed = 0.0
        self.history_tail: dict[str, float] = {}
        self._preview = self._preview_batch(root)

    # ---- construction -------------------------------------------------------------------

    def _make_run(self, name: str, gan: bool) -> Run:
        cfg = self.cfg
        gen = build_generator(self.net_cfg).to(self.device)
        disc = Discriminators(self.net_cfg).to(self.device) if gan else None
        if cfg.channels_last:
            gen = gen.to(memory_format=torch.channels_last)
            if disc is not None:
                disc = disc.to(memory_format=torch.channels_last)
        if self.world > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            gen = nn.parallel.DistributedDataParallel(gen, device_ids=ids)
            if disc is not None:
                disc = nn.parallel.DistributedDataParallel(disc, device_ids=ids)
        betas = (cfg.beta1, cfg.beta2)
        opt_g = torch.optim.Adam(gen.parameters(), lr=cfg.lr, betas=betas)
        opt_d = torch.optim.Adam(disc.parameters(), lr=cfg.lr, betas=betas) if disc else None
        return Run(name, gen, disc, opt_g, opt_d)  # type: ignore[arg-type]

    def _preview_batch(self, root: Path) -> dict[str, np.ndarray]:
        """Four fixed samples for the sample grids, held out if a held-out split exists."""
        try:
            held = Shad3sDataset(
                root,
                self.cfg.eval_split,
                self.cfg.size,
                masks=self.masks,
                texture_windows=self.cfg.texture_windows,
            )
        except Exception:  # noqa: BLE001 - any trouble: preview on training data instead
            held = None
        src = held if held is not None and len(held) else self.data
        n = min(4, len(src))
        idx = np.linspace(0, len(src) - 1, n).astype(int)
        src.rng = np.random.default_rng(1234)
        return src.batch(idx)

    # ---- one step ----------------------------------------------------------------------

    @staticmethod
    def _unwrap(m: nn.Module) -> nn.Module:
        return m.module if isinstance(m, nn.parallel.DistributedDataParallel) else m

    def _tensors(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        out = {}
        for k, v in batch.items():
            t = torch.from_numpy(v).to(self.device, non_blocking=True)
            if self.cfg.channels_last and t.dim() == 4:  # not the (B, H, W) tone labels
                t = t.contiguous(memory_format=torch.channels_last)
            out[k] = t
        return out

    def _targets(self, b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        t = {"sketch": b["sk"]}
        if self.masks:
            t["masks"] = b["masks"]
        return t

    def gan_loss(self, logits: torch.Tensor, real: bool) -> torch.Tensor:
        """The adversarial loss of PatchGAN logits against "real" (1) or "fake" (0)."""
        target = torch.full_like(logits, 1.0 if real else 0.0)
        if self.cfg.gan_mode == "lsgan":
            return F.mse_loss(logits, target)
        return F.binary_cross_entropy_with_logits(logits, target)

    def step_run(self, run: Run, b: dict[str, torch.Tensor]) -> dict[str, float]:
        cfg = self.cfg
        run.gen.train()
        out = run.gen(b["cnt"], b["ill"], b["tex"])
        targets = self._targets(b)
        losses: dict[str, float] = {}
        if run.disc is not None and run.opt_d is not None:
            # D step (Eq. 4.4/4.6): real pairs -> 1, generated pairs -> 0.
            run.disc.train()
            disc = self._unwrap(run.disc)
            loss_d = torch.zeros((), device=self.device)
            for key, real in targets.items():
                cond = disc.conditions(key, b, out)
                fake_logits = run.disc(key, cond, out[key].detach())
                real_logits = run.disc(key, cond, real)
                loss_d = loss_d + 0.5 * (
                    self.gan_loss(fake_logits, False) + self.gan_loss(real_logits, True)
                )
            run.opt_d.zero_grad(set_to_none=True)
            loss_d.backward()
            run.opt_d.step()
            losses["d"] = float(loss_d.detach())
        # G step: lambda * (L1 of the sketch + the masks' cross-entropy) (+ the adversarial
        # term, D frozen for it). The masks are binary: cross-entropy on G1's logits keeps a
        # gradient where L1 through a saturated tanh has none (daemon/models/hatch_nets.py).
        loss_l1 = F.l1_loss(out["sketch"], targets["sketch"])
        loss_g = cfg.lambda_l1 * loss_l1
        if "masks" in targets:
            loss_mask = F.binary_cross_entropy_with_logits(
                out["mask_logits"], (targets["masks"] + 1.0) * 0.5
            )
            loss_g = loss_g + cfg.lambda_l1 * loss_mask
            losses["mask_bce"] = float(loss_mask.detach())
        if cfg.lambda_tone > 0:
            log_p = torch.log(out["tones"].float().clamp_min(1e-6))
            loss_tone = F.nll_loss(log_p, b["tones"], ignore_index=TONE_IGNORE)
            loss_g = loss_g + cfg.lambda_tone * loss_tone
            losses["tone_xent"] = float(loss_tone.detach())
        if run.disc is not None:
            disc = self._unwrap(run.disc)
            for p in run.disc.parameters():
                p.requires_grad_(False)
            adv = torch.zeros((), device=self.device)
            for key in targets:
                logits = run.disc(key, disc.conditions(key, b, out), out[key])
                adv = adv + self.gan_loss(logits, True)
            for p in run.disc.parameters():
                p.requires_grad_(True)
            loss_g = loss_g + adv
            losses["g_adv"] = float(adv.detach())
        run.opt_g.zero_grad(set_to_none=True)
        loss_g.backward()
        run.opt_g.step()
        losses["l1"] = float(loss_l1.detach())
        return losses

    # ---- schedule -----------------------------------------------------------------------

    def progress(self) -> float:
        p = self.iteration / self.cfg.iterations
        if self.cfg.max_minutes > 0:
            p = max(p, self.elapsed / (60.0 * self.cfg.max_minutes))
        return min(1.0, p)

    def stage(self) -> int:
        """The curriculum's current max solid count (§4.7.1: single solids first)."""
        stages = self.cfg.curriculum
        k = min(len(stages) - 1, int(self.progress() * len(stages)))
        return stages[k]

    def pool(self) -> np.ndarray:
        """Training indices for the current stage; falls back to the simplest subsets present."""
        idx = self.data.indices_upto(self.stage())
        if len(idx) == 0:
            lowest = min(self.data.available_subsets())
            idx = self.data.indices_upto(lowest)
        return idx

    def set_lr(self) -> float:
        """Constant, then linear decay to 0 from `decay_from` of the run (pix2pix 'linear')."""
        p, d = self.progress(), self.cfg.decay_from
        scale = 1.0 if p <= d else max(0.0, 1.0 - (p - d) / max(1e-9, 1.0 - d))
        lr = self.cfg.lr * scale
        for run in self.runs:
            for opt in (run.opt_g, run.opt_d):
                if opt is not None:
                    for g in opt.param_groups:
                        g["lr"] = lr
        return lr

    # ---- checkpoints --------------------------------------------------------------------

    def state(self) -> dict[str, Any]:
        runs = {}
        for r in self.runs:
            runs[r.name] = {
                "gen": self._unwrap(r.gen).state_dict(),
                "opt_g": r.opt_g.state_dict(),
                "disc": self._unwrap(r.disc).state_dict() if r.disc else None,
                "opt_d": r.opt_d.state_dict() if r.opt_d else None,
            }
        return {
            "config": self.cfg.as_dict(),
            "net": self.net_cfg.as_dict(),
            "iteration": self.iteration,
            "elapsed": self.elapsed,
            "runs": runs,
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "train_ids": [e.id for e in self.data.entries],
        }

    def save(self, name: str = "ckpt_last.pt") -> Path:
        if self.rank != 0:
            return self.out / name
        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / name
        tmp = path.with_suffix(".tmp")
        torch.save(self.state(), tmp)
        os.replace(tmp, path)  # atomic: a kill mid-save never leaves a broken checkpoint
        return path

    def resume(self, path: Path) -> None:
        ck = load_checkpoint(
            path,
            self.device,
            hint="restore it, or rerun with --restart to train from scratch into this folder",
        )
        if ck["net"] != self.net_cfg.as_dict():
            raise RuntimeError(
                f"{path} was trained with model {ck['net']}, not {self.net_cfg.as_dict()}; "
                "use another --out folder or the same config"
            )
        for r in self.runs:
            if r.name not in ck["runs"]:
                raise RuntimeError(f"{path} has no run {r.name!r} (has {sorted(ck['runs'])})")
            s = ck["runs"][r.name]
            self._unwrap(r.gen).load_state_dict(s["gen"])
            r.opt_g.load_state_dict(s["opt_g"])
            if r.disc is not None and s["disc"] is not None:
                self._unwrap(r.disc).load_state_dict(s["disc"])
                r.opt_d.load_state_dict(s["opt_d"])  # type: ignore[union-attr]
        self.iteration = int(ck["iteration"])
        self.elapsed = float(ck["elapsed"])
        self.rng.bit_generator.state = ck["rng"]
        torch.set_rng_state(ck["torch_rng"])

    # ---- outputs ------------------------------------------------------------------------

    def log_metrics(self, rec: dict[str, Any]) -> None:
        if self.rank != 0:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        with open(self.out / "metrics.jsonl", "a") as fh:
            fh.write(json.dumps(rec) + "\n")

    @torch.no_grad()
    def sample_grid(self) -> Path | None:
        """Rows: the preview samples; columns: contour, hint, each run's prediction, truth."""
        if self.rank != 0:
            return None
        b = self._tensors(self._preview)
        cols = [self._preview["cnt"][:, 0], self._preview["ill"][:, 0]]
        for r in self.runs:
            g = self._unwrap(r.gen)
            g.eval()
            cols.append(g(b["cnt"], b["ill"], b["tex"])["sketch"][:, 0].float().cpu().numpy())
            g.train()
        cols.append(self._preview["sk"][:, 0])
        rows = [np.concatenate([c[i] for c in cols], axis=1) for i in range(len(cols[0]))]
        grid = to_uint8(np.concatenate(rows, axis=0))
        path = self.out / "samples" / f"iter_{self.iteration:06d}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        import cv2

        cv2.imwrite(str(path), grid)
        return path

    # ---- the loop -----------------------------------------------------------------------

    def train(self, show_progress: bool = True) -> dict[str, float]:
        from tqdm import tqdm

        cfg = self.cfg
        if self.rank == 0:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "config.json").write_text(json.dumps(cfg.as_dict(), indent=2))
            log.info(
                "training %s: G %.2fM params, %d samples, subsets %s, device %s",
                [r.name for r in self.runs],
                count_parameters(self._unwrap(self.runs[0].gen)) / 1e6,
                len(self.data),
                self.data.available_subsets(),
                self.device,
            )
        bar = tqdm(
            total=cfg.iterations,
            initial=self.iteration,
            disable=not show_progress or self.rank != 0,
            desc=f"train-hatch {self.net_cfg.variant}",
            dynamic_ncols=True,
        )
        last_ckpt = time.monotonic()
        sums: dict[str, float] = {}
        n_sum = 0
        t_start = time.monotonic() - self.elapsed
        with stop_requests() as stop:
            while self.iteration < cfg.iterations and self.progress() < 1.0 and not stop:
                if cfg.refresh_every and self.iteration % cfg.refresh_every == 0 and self.iteration:
                    self.data.refresh()
                pool = self.pool()
                lr = self.set_lr()
                picks = self.rng.choice(pool, size=cfg.batch, replace=len(pool) < cfg.batch)
                b = self._tensors(self.data.batch(picks))
                for r in self.runs:
                    for k, v in self.step_run(r, b).items():
                        sums[f"{r.name}/{k}"] = sums.get(f"{r.name}/{k}", 0.0) + v
                n_sum += 1
                self.iteration += 1
                self.elapsed = time.monotonic() - t_start
                bar.update(1)
                if self.iteration % cfg.log_every == 0 or self.iteration == cfg.iterations:
                    means = {k: v / n_sum for k, v in sums.items()}
                    self.history_tail = means
                    self.log_metrics(
                        {
                            "iter": self.iteration,
                            "time_s": round(self.elapsed, 1),
                            "stage_max_solids": self.stage(),
                            "pool": int(len(pool)),
                            "lr": lr,
                            "gan_mode": cfg.gan_mode,
                            **{k: round(v, 5) for k, v in means.items()},
                        }
                    )
                    bar.set_postfix({k: f"{v:.3f}" for k, v in means.items() if k.endswith("l1")})
                    sums, n_sum = {}, 0
                if cfg.sample_every and self.iteration % cfg.sample_every == 0:
                    self.sample_grid()
                due = time.monotonic() - last_ckpt > 60 * cfg.ckpt_minutes
                if (cfg.ckpt_every and self.iteration % cfg.ckpt_every == 0) or due:
                    self.save()
                    last_ckpt = time.monotonic()

        bar.close()
        self.save()
        self.sample_grid()
        if self.rank == 0:
            if stop:
                print(
                    f"stopped at iteration {self.iteration} ({stop[0].name}); saved "
                    f"{self.out / 'ckpt_last.pt'}; rerun the same command to resume",
                    file=sys.stderr,
                )
            log.info("done: %d iterations in %.1f min", self.iteration, self.elapsed / 60)
        return self.history_tail


@contextlib.contextmanager
def stop_requests() -> Iterator[list[signal.Signals]]:
    """Ctrl-C or SIGTERM asks the loop to stop after the current iteration (so the checkpoint
    it then saves is a consistent one); a second Ctrl-C interrupts at once."""
    stop: list[signal.Signals] = []
    if threading.current_thread() is not threading.main_thread():
        yield stop  # signals can only be caught on the main thread
        return

    def on_signal(signum: int, frame: object) -> None:
        if stop and signum == signal.SIGINT:
            raise KeyboardInterrupt
        stop.append(signal.Signals(signum))

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)


CHECKPOINT_KEYS = ("config", "net", "iteration", "elapsed", "runs")


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu", hint: str = "") -> dict:
    """A hatching run's checkpoint: a full pickle (it holds the RNG states), our own file."""
    return read(
        path,
        "DHI hatching",
        CHECKPOINT_KEYS,
        weights_only=False,
        map_location=map_location,
        hint=hint,
    )


def generator_state(ckpt_path: Path, run: str = "gan") -> tuple[dict, HatchNetConfig, dict]:
    """(generator state_dict, net config, checkpoint meta) from a training checkpoint."""
    ck = load_checkpoint(ckpt_path, hint="give the ckpt_last.pt of a `dhi train-hatch` run")
    if run not in ck["runs"]:
        raise KeyError(f"{ckpt_path} has runs {sorted(ck['runs'])}, not {run!r}")
    meta = {k: ck[k] for k in ("config", "iteration", "elapsed", "train_ids")}
    return ck["runs"][run]["gen"], HatchNetConfig.from_dict(ck["net"]), meta


def run_training(cfg: TrainConfig, out: Path, resume: bool = True, progress: bool = True) -> int:
    trainer = Trainer(cfg, out)
    last = Path(out) / "ckpt_last.pt"
    if resume and last.exists():
        trainer.resume(last)
        if trainer.rank == 0:
            print(f"resumed {last} at iteration {trainer.iteration}", file=sys.stderr)
    trainer.train(show_progress=progress)
    if trainer.world > 1:
        torch.distributed.destroy_process_group()
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point for torchrun (`python -m training.hatch.train`); `dhi train-hatch` wraps it."""
    from training.hatch.cli import train_parser

    p = argparse.ArgumentParser(prog="python -m training.hatch.train")
    train_parser(p)
    args = p.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    sys.exit(main())
