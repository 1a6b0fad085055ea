"""`dhi train-seg`: train the segmentation U-Net from a TOML config.

Seeded and resumable: `<out>/last.pt` is written every few minutes (and on
Ctrl-C / SIGTERM), `<out>/best.pt` whenever validation mIoU improves, and a
rerun of the same command resumes from `last.pt`. Metrics go to
`<out>/metrics.jsonl`, plots to `<out>/val_iou.png` and `<out>/val_loss.png`.
A non-finite loss stops the run with a message; the last good checkpoint is
kept untouched. Multi-GPU: launch with `torchrun --nproc-per-node N -m
training.seg.train --config ...`; DDP and a DistributedSampler split the work.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from torch.utils.data import DataLoader, Sampler
from torch.utils.data.distributed import DistributedSampler

from daemon.models.seg_unet import NetSpec, SegUNet, image_to_tensor
from training.lines.augment import HardLooks
from training.lines.sample import LineSample
from training.provenance import git_commit
from training.seg import checkpoint
from training.seg.config import VAL_LOOKS, TrainConfig
from training.seg.data import LinesDataset, fixed_set
from training.seg.losses import class_weights, label_frequencies, seg_loss
from training.seg.metrics import SegScore


class TrainingStopped(RuntimeError):
    """Training cannot go on (NaN loss, bad checkpoint); the message says what to do."""


class EpochSampler(Sampler[int]):
    """A seeded permutation per epoch (or a DistributedSampler's shard), resumable mid-epoch.

    Indices come in runs of `group` consecutive items, so that the crops cut from one
    generated drawing (LinesDataset's crops_per_sample) reach the same worker back to back.
    """

    def __init__(self, n: int, seed: int, distributed: bool, group: int = 1) -> None:
        self.n, self.seed, self.epoch, self.skip, self.group = n, seed, 0, 0, max(1, group)
        groups = range(n // self.group)
        self.dist = DistributedSampler(groups, shuffle=True, seed=seed) if distributed else None

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.epoch, self.skip = epoch, skip
        if self.dist is not None:
            self.dist.set_epoch(epoch)

    def _order(self) -> list[int]:
        if self.dist is not None:
            groups = list(self.dist)
        else:
            g = torch.Generator().manual_seed(self.seed * 100003 + self.epoch)
            groups = torch.randperm(self.n // self.group, generator=g).tolist()
        return [k * self.group + j for k in groups for j in range(self.group)]

    def __iter__(self) -> Iterator[int]:
        return iter(self._order()[self.skip :])

    def __len__(self) -> int:
        return len(self._order()) - self.skip


def weights_finite(model: torch.nn.Module) -> bool:
    return all(
        bool(torch.isfinite(t).all()) for t in model.state_dict().values() if t.is_floating_point()
    )


def nan_message(value: float, step: int, last_path: Path, cfg: TrainConfig) -> str:
    if last_path.exists():
        kept = f"{last_path} (step {torch.load(last_path, weights_only=True)['step']})"
    else:
        kept = "none (no checkpoint was written yet)"
    return (
        f"the loss became {value} at step {step}; training stopped. The last good checkpoint is "
        f"{kept}. Lower optim.lr (now {cfg.optim.lr}) or set optim.clip, then rerun to resume."
    )


def _worker_init(_: int) -> None:
    """A data worker: one thread, and deaf to SIGTERM. `kill` of the process group (a job
    scheduler's, or `pkill -f` matching the command line the workers share) would otherwise
    kill the workers first, and the run would die with "DataLoader worker killed" before it
    saves; the main process stops the workers itself once it has saved."""
    torch.set_num_threads(1)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def pick_device(name: str) -> torch.device:
    if name == "cuda" or (name == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise TrainingStopped("run.device is cuda but no CUDA device is visible")
        local = int(os.environ.get("LOCAL_RANK", 0))
        return torch.device("cuda", local)
    return torch.device("cpu")


def schedule_progress(cfg: TrainConfig, step: int, elapsed_s: float = 0.0) -> float:
    """How far the run is through its schedule after warm-up, 0..1: by steps, or with
    "cosine-time" by the time budget when that runs out first (on a shared CPU the step rate
    is unknown)."""
    o = cfg.optim
    t = min(1.0, max(0, step - o.warmup) / max(1, o.steps - o.warmup))
    if o.schedule == "cosine-time" and cfg.run.max_minutes > 0:
        t = max(t, min(1.0, elapsed_s / (cfg.run.max_minutes * 60)))
    return t


def lr_at(cfg: TrainConfig, step: int, elapsed_s: float = 0.0) -> float:
    """Warm-up, then cosine decay to 2% over the schedule (schedule_progress)."""
    o = cfg.optim
    if step < o.warmup:
        return o.lr * (step + 1) / o.warmup
    if o.schedule == "constant":
        return o.lr
    t = schedule_progress(cfg, step, elapsed_s)
    return o.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * t)))


def bf16_at(cfg: TrainConfig, step: int, elapsed_s: float = 0.0) -> bool:
    """Whether this step's forward pass runs under bf16 autocast (run.amp, run.amp_until)."""
    if cfg.run.amp != "bf16":
        return False
    return cfg.run.amp_until >= 1.0 or schedule_progress(cfg, step, elapsed_s) < cfg.run.amp_until


def make_optimizer(cfg: TrainConfig, params: Any) -> torch.optim.Optimizer:
    if cfg.optim.name == "rmsprop":
        return torch.optim.RMSprop(
            params, lr=cfg.optim.lr, alpha=cfg.optim.alpha, weight_decay=cfg.optim.weight_decay
        )
    return torch.optim.Adam(params, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)


def estimate_omega(cfg: TrainConfig) -> torch.Tensor:
    """Eq. 3.2's class weights from the label frequencies of a fixed batch of training samples."""
    ds = LinesDataset(
        "train", cfg.data.freq_samples, cfg.data.sources, cfg.data.size, None, seed=cfg.run.seed
    )
    labels = torch.stack([ds[i][1] for i in range(len(ds))])
    return class_weights(label_frequencies(labels))


@torch.no_grad()
def evaluate(
    model: torch.nn.Module,
    samples: list[LineSample],
    device: torch.device,
    loss_kind: str,
    omega: torch.Tensor,
    batch: int = 8,
) -> dict[str, Any]:
    """Objective, plain cross-entropy, per-class IoU and vertex recall over a fixed sample list."""
    was_training = model.training
    model.eval()
    score = SegScore()
    tot_obj = tot_xent = 0.0
    for i in range(0, len(samples), batch):
        chunk = samples[i : i + batch]
        x = image_to_tensor(torch.from_numpy(np.stack([s.image for s in chunk])))[:, None].to(
            device
        )
        y = torch.from_numpy(np.stack([s.labels for s in chunk]).astype(np.int64)).to(device)
        logits = model(x)
        tot_obj += float(seg_loss(loss_kind, logits, y, omega)) * len(chunk)
        tot_xent += float(seg_loss("xent", logits, y)) * len(chunk)
        pred = logits.argmax(dim=1).cpu().numpy()
        for p, s in zip(pred, chunk, strict=True):
            score.add(p, s.labels)
    model.train(was_training)
    out: dict[str, Any] = score.summary()
    out["loss"] = tot_obj / len(samples)
    out["xent"] = tot_xent / len(samples)
    return out


def evaluate_looks(
    model: torch.nn.Module,
    sets: dict[str, list[LineSample]],
    device: torch.device,
    loss_kind: str,
    omega: torch.Tensor,
) -> dict[str, Any]:
    """``evaluate`` on each validation look; with several, every score is the mean over the
    looks (each look counts the same, whatever its pixels) and ``looks`` keeps them apart."""
    per = {
        look: evaluate(model, samples, device, loss_kind, omega) for look, samples in sets.items()
    }
    if len(per) == 1:
        return next(iter(per.values()))
    first = next(iter(per.values()))
    mean = {key: float(np.mean([m[key] for m in per.values()])) for key in first}
    mean["images"] = sum(m["images"] for m in per.values())
    return {**mean, "looks": per}


def _plots(out: Path) -> None:
    try:
        from training.seg.plots import plot_runs

        plot_runs([out], out)
    except Exception as exc:  # noqa: BLE001 - a plot failure must never stop training
        print(f"(could not draw plots: {exc})", file=sys.stderr)


def train(cfg: TrainConfig, fresh: bool = False, quiet: bool = False) -> dict[str, Any]:
    """Run (or resume) training; returns the best validation metrics."""
    from tqdm import tqdm

    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    device = pick_device(cfg.run.device)
    if distributed:
        import torch.distributed as dist

        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        rank = dist.get_rank()
        if device.type == "cuda":
            torch.cuda.set_device(device)
    else:
        rank = 0
    main = rank == 0
    torch.set_num_threads(cfg.run.threads)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True  # fixed crop size: let cuDNN pick its kernels
    torch.manual_seed(cfg.run.seed + rank)
    out = Path(cfg.run.out)
    last_path, best_path, log_path = out / "last.pt", out / "best.pt", out / "metrics.jsonl"

    model = SegUNet(cfg.net).to(device)
    if distributed and device.type == "cuda":
        # BatchNorm statistics over the global batch (SyncBatchNorm needs GPUs).
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    optim = make_optimizer(cfg, model.parameters())
    step, epoch, batch_in_epoch = 0, 0, 0
    elapsed_before = 0.0  # training seconds of earlier sessions of this run
    best: dict[str, Any] = {"miou": -1.0}
    ck: dict[str, Any] = {}  # the checkpoint resumed from, if any
    run_commit = git_commit()  # the code this run trains with, for the model card
    if fresh and main:
        for p in (last_path, best_path, log_path):
            p.unlink(missing_ok=True)
    if last_path.exists():
        try:
            ck = checkpoint.load(last_path)
        except checkpoint.CheckpointError as exc:
            raise TrainingStopped(
                f"{exc}; start over with --fresh, or delete {last_path} to keep best.pt"
            ) from None
        if NetSpec.from_json(ck["spec"]) != cfg.net:
            raise TrainingStopped(
                f"{last_path} holds {NetSpec.from_json(ck['spec']).name}, but the config asks for "
                f"{cfg.net.name}: use another run.out or --fresh"
            )
        model.load_state_dict(ck["model"])
        optim.load_state_dict(ck["optim"])
        step, epoch, batch_in_epoch = ck["step"], ck["epoch"], ck["batch_in_epoch"]
        best = ck.get("best", best)
        elapsed_before = float(ck.get("elapsed_s", 0.0))
        if ck.get("commit", run_commit) != run_commit and main and not quiet:
            print(
                f"warning: {last_path} began at commit {ck['commit']}, the code is now at "
                f"{run_commit}; the model card will name the first",
                file=sys.stderr,
            )
        run_commit = ck.get("commit", run_commit)  # a resumed run keeps the commit it began at
        omega = torch.tensor(ck["omega"])
        if main and not quiet:
            print(f"resuming {cfg.run.name} from {last_path} at step {step}", file=sys.stderr)
    elif cfg.run.init_from:
        try:
            init = checkpoint.load_init(Path(cfg.run.init_from))
        except checkpoint.CheckpointError as exc:
            raise TrainingStopped(f"run.init_from: {exc}") from None
        if NetSpec.from_json(init["spec"]) != cfg.net:
            raise TrainingStopped(
                f"run.init_from {cfg.run.init_from} holds {NetSpec.from_json(init['spec']).name}, "
                f"but the config asks for {cfg.net.name}"
            )
        model.load_state_dict(init["model"])
        omega = torch.tensor(init["omega"]) if "omega" in init else estimate_omega(cfg)
        if main and not quiet:
            print(f"fine-tuning {cfg.run.name} from {cfg.run.init_from}", file=sys.stderr)
    else:
        omega = estimate_omega(cfg)
    # The moving average starts from the weights the run starts (or resumes) from.
    ema = (
        AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(cfg.optim.ema), use_buffers=True)
        if cfg.optim.ema > 0
        else None
    )
    if ema is not None and "ema" in ck:
        ema.load_state_dict(ck["ema"])
    judged = ema.module if ema is not None else model  # what validation, best.pt and export see
    net = (
        torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device] if device.type == "cuda" else None
        )
        if distributed
        else model
    )

    ds = LinesDataset(
        "train",
        cfg.data.epoch_size,
        cfg.data.sources,
        cfg.data.size,
        cfg.data.crop,
        seed=cfg.run.seed,
        crops_per_sample=cfg.data.crops_per_sample,
        looks=HardLooks(cfg.data.faint_ink, cfg.data.uneven_light),
    )
    sampler = EpochSampler(len(ds), cfg.run.seed, distributed, cfg.data.crops_per_sample)
    val = (
        {
            look: fixed_set(
                "val",
                cfg.data.val_per_source,
                cfg.data.sources,
                cfg.data.size,
                looks=HardLooks(*VAL_LOOKS[look]),
            )
            for look in cfg.data.val_looks
        }
        if main
        else {}
    )

    def payload(best_weights: bool = False) -> dict[str, Any]:
        """last.pt holds the raw weights (and the average, to resume); best.pt the judged ones."""
        extra = {"ema": ema.state_dict(), "ema_decay": cfg.optim.ema} if ema is not None else {}
        return {
            "model": (judged if best_weights else model).state_dict(),
            **extra,
            "optim": optim.state_dict(),
            "step": step,
            "epoch": epoch,
            "batch_in_epoch": batch_in_epoch,
            "spec": cfg.net.as_json(),
            "config": cfg.as_json(),
            "omega": omega.tolist(),
            "best": best,
            "elapsed_s": elapsed_before + time.time() - t_start,
            "commit": run_commit,
        }

    stop_signal: list[int] = []
    if main:
        signal.signal(signal.SIGTERM, lambda signum, frame: stop_signal.append(signum))
    out.mkdir(parents=True, exist_ok=True)
    log = open(log_path, "a") if main else None  # noqa: SIM115 - closed in finally
    t_start = time.time()
    t_ckpt = time.time()
    bar = tqdm(
        total=cfg.optim.steps,
        initial=step,
        disable=not main or quiet,
        desc=cfg.run.name,
        unit="step",
    )
    running: list[float] = []

    def write(record: dict[str, Any]) -> None:
        if log is not None:
            log.write(json.dumps(record) + "\n")
            log.flush()

    def validate_now() -> None:
        nonlocal best
        metrics = evaluate_looks(judged, val, device, cfg.loss.kind, omega)
        write(
            {
                "step": step,
                "epoch": epoch,
                "time": elapsed_before + time.time() - t_start,
                "val": metrics,
            }
        )
        bar.set_postfix(miou=f"{metrics['miou']:.4f}", vtx=f"{metrics['iou_vertex']:.3f}")
        if metrics["miou"] > best.get("miou", -1.0):
            best = {**metrics, "step": step}
            checkpoint.save(best_path, payload(best_weights=True))

    try:
        while step < cfg.optim.steps:
            ds.set_epoch(epoch)
            sampler.set_epoch(epoch, skip=batch_in_epoch * cfg.optim.batch)
            loader = DataLoader(
                ds,
                batch_size=cfg.optim.batch,
                sampler=sampler,
                num_workers=cfg.data.workers,
                drop_last=True,
                persistent_workers=False,
                worker_init_fn=_worker_init,
            )
            for images, labels in loader:
                now = elapsed_before + time.time() - t_start
                for group in optim.param_groups:
                    group["lr"] = lr_at(cfg, step, now)
                x = image_to_tensor(images)[:, None].to(device, non_blocking=True)
                y = labels.to(device, non_blocking=True)
                in_bf16 = bf16_at(cfg, step, now)  # logged with the step it ran
                with torch.autocast(device.type, torch.bfloat16, enabled=in_bf16):
                    logits = net(x)
                loss = seg_loss(cfg.loss.kind, logits.float(), y, omega)
                if not torch.isfinite(loss):
                    raise TrainingStopped(nan_message(float(loss.detach()), step, last_path, cfg))
                optim.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.optim.clip > 0:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.clip)
                optim.step()
                if ema is not None:
                    ema.update_parameters(model)
                step += 1
                batch_in_epoch += 1
                running.append(loss.item())
                elapsed = elapsed_before + time.time() - t_start
                stop_now = bool(stop_signal) or (
                    cfg.run.max_minutes > 0 and elapsed > cfg.run.max_minutes * 60
                )
                if distributed:
                    # Every rank must stop at the same step, or the others hang in all-reduce.
                    flag = torch.tensor([float(stop_now)], device=device)
                    torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
                    stop_now = bool(flag.item())
                if main:
                    bar.update(1)
                    if step % cfg.run.log_every == 0:
                        write(
                            {
                                "step": step,
                                "epoch": epoch,
                                "time": elapsed,
                                "loss": float(np.mean(running)),
                                "lr": optim.param_groups[0]["lr"],
                                "bf16": in_bf16,
                            }
                        )
                        bar.set_description(f"{cfg.run.name} loss {np.mean(running):.4f}")
                        running.clear()
                    if step % cfg.run.val_every == 0 or step == cfg.optim.steps:
                        validate_now()
                        _plots(out)
                    if time.time() - t_ckpt > cfg.run.checkpoint_minutes * 60 or stop_now:
                        if not weights_finite(model):
                            # Never overwrite the last good checkpoint with broken weights.
                            raise TrainingStopped(nan_message(float("nan"), step, last_path, cfg))
                        checkpoint.save(last_path, payload())
                        t_ckpt = time.time()
                if stop_now:
                    if main:
                        reason = (
                            "signal" if stop_signal else f"time budget of {cfg.run.max_minutes} min"
                        )
                        print(
                            f"\nstopping at step {step} ({reason}); resume by rerunning",
                            file=sys.stderr,
                        )
                        if not stop_signal:
                            validate_now()
                            _plots(out)
                    return best
                if step >= cfg.optim.steps:
                    break
            else:
                epoch += 1
                batch_in_epoch = 0
        if main:
            checkpoint.save(last_path, payload())
            _plots(out)
        if distributed:
            import torch.distributed as dist

            # The other ranks wait while rank 0 writes: tearing the process group down under
            # a peer that is still busy aborted a rank at exit (SIGABRT) now and then.
            dist.barrier()
        return best
    except KeyboardInterrupt:
        if main:
            checkpoint.save(last_path, payload())
            print(
                f"\ninterrupted at step {step}; saved {last_path}; rerun to resume", file=sys.stderr
            )
        raise
    finally:
        bar.close()
        if log is not None:
            log.close()
        if distributed:
            import torch.distributed as dist

            dist.destroy_process_group()


def main(argv: list[str] | None = None) -> int:
    """Entry for `python -m training.seg.train` (what torchrun launches)."""
    p = argparse.ArgumentParser(prog="python -m training.seg.train")
    p.add_argument("--config", required=True)
    p.add_argument("--fresh", action="store_true")
    args = p.parse_args(argv)
    from training.cli_seg import run_train

    return run_train(args.config, args.fresh)


if __name__ == "__main__":
    sys.exit(main())
