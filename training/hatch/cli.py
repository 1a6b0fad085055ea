"""`dhi train-hatch`, `dhi eval-hatch`, `dhi export-hatch`: the hatching models' life cycle.

dhi train-hatch --variant dm --config cpu --out runs/hatch_dm
dhi export-hatch runs/hatch_dm/ckpt_last.pt --name hatch_dm
dhi eval-hatch --model hatch_dm --model runs/hatch_dm/ckpt_last.pt:l1 --out runs/eval
"""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
from pathlib import Path


def _overrides(ns: argparse.Namespace) -> dict:
    o = {}
    keys = (
        "variant",
        "data",
        "iterations",
        "max_minutes",
        "batch",
        "size",
        "threads",
        "device",
        "gan_mode",
        "lambda_tone",
    )
    for key in keys:
        v = getattr(ns, key, None)
        if v is not None:
            o[key] = v
    if getattr(ns, "baseline", None) is not None:
        o["baseline"] = ns.baseline
    if getattr(ns, "l1_only", False):
        o["gan"] = False
    return o


def cmd_train(ns: argparse.Namespace) -> int:
    from training.hatch.config import ConfigError, load_config
    from training.hatch.dataset import DatasetError
    from training.hatch.train import run_training

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    try:
        cfg = load_config(ns.config, _overrides(ns))
        out = Path(ns.out or f"runs/hatch_{cfg.net().variant}")
        return run_training(cfg, out, resume=not ns.restart, progress=not ns.no_progress)
    except (ConfigError, DatasetError, RuntimeError) as exc:
        print(f"dhi train-hatch: {exc}", file=sys.stderr)
        return 2


def train_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="cpu", help="TOML file or bundled name: cpu, gpu, ddp")
    p.add_argument("--variant", choices=["dm", "sp", "se"], help="override the config's variant")
    p.add_argument("--out", help="run folder (checkpoints, metrics, samples); resumes if present")
    p.add_argument("--data", help="SHAD3S data root (default: the config's, data/shad3s)")
    p.add_argument("--iterations", type=int)
    p.add_argument("--max-minutes", type=float, dest="max_minutes")
    p.add_argument("--batch", type=int)
    p.add_argument("--size", type=int)
    p.add_argument("--threads", type=int)
    p.add_argument(
        "--device",
        choices=["auto", "cpu", "cuda"],
        help="override the config's device (e.g. try the gpu config on a CPU: --device cpu)",
    )
    p.add_argument(
        "--lambda-tone",
        type=float,
        dest="lambda_tone",
        help="weight of the TAM head's tone cross-entropy (0: off; may change on resume)",
    )
    p.add_argument(
        "--gan-mode",
        choices=["vanilla", "lsgan"],
        dest="gan_mode",
        help="adversarial loss: BCE (the seed's) or least squares; may change on resume",
    )
    p.add_argument(
        "--baseline",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also train the L1-only twin on the same batches",
    )
    p.add_argument("--l1-only", action="store_true", help="train only the plain L1 U-Net")
    p.add_argument("--restart", action="store_true", help="ignore an existing checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar (for log files)")
    p.set_defaults(func=cmd_train)


def cmd_export(ns: argparse.Namespace) -> int:
    from training.hatch.export import export

    ckpt = Path(ns.checkpoint)
    if not ckpt.exists():
        print(f"dhi export-hatch: {ckpt}: no such checkpoint", file=sys.stderr)
        return 2
    command = ns.command or "dhi " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    try:
        path = export(ckpt, ns.name, ns.run, Path(ns.data) if ns.data else None, command)
    except (KeyError, RuntimeError) as exc:
        print(f"dhi export-hatch: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path} and {path.with_suffix('.pt')}")
    return 0


def cmd_eval(ns: argparse.Namespace) -> int:
    from training.hatch.evaluate import EvalError, run_eval

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    try:
        return run_eval(ns)
    except EvalError as exc:
        print(f"dhi eval-hatch: {exc}", file=sys.stderr)
        return 2


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-hatch", help="train a SHAD3S hatching model (DM, SP, SE)")
    train_parser(p)

    p = sub.add_parser("export-hatch", help="ship a checkpoint as fp16 weights + model card")
    p.add_argument("checkpoint", help="run folder's ckpt_last.pt")
    p.add_argument("--name", default="hatch_dm", help="weights name (daemon/weights/NAME.pt)")
    p.add_argument("--run", default="gan", help="which generator: gan (default) or l1")
    p.add_argument("--data", help="data root (default: the one it trained on)")
    p.add_argument("--command", help="training command to record in the card")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("eval-hatch", help="PSNR/SSIM, light consistency, timing, result grid")
    p.add_argument(
        "--model",
        action="append",
        required=True,
        help="shipped weights name (hatch_dm), `shipped` (every shipped variant) or "
        "CHECKPOINT[:RUN] (run gan|l1); repeatable",
    )
    p.add_argument("--label", action="append", help="table label per --model (default: derived)")
    p.add_argument("--data", default="data/shad3s", help="SHAD3S data root")
    p.add_argument("--split", default="test", help="held-out split (scenes never trained on)")
    p.add_argument("--limit", type=int, default=200, help="at most this many held-out samples")
    p.add_argument("--out", default="runs/hatch_eval", help="folder for the table, grid, JSON")
    p.add_argument("--threads", type=int, default=2, help="CPU threads for the timings")
    p.add_argument("--no-light", action="store_true", help="skip the light-consistency probe")
    p.add_argument("--no-fid", action="store_true", help="skip FID/KID (the eval extra)")
    p.add_argument("--update-card", action="store_true", help="write metrics into the cards")
    p.add_argument("--curves", help="a run's metrics.jsonl: also plot its training curves")
    p.add_argument(
        "--progressive",
        metavar="DIR",
        help="also score every model on Fig. 4.8's sets made by `dhi synth-progressive --out DIR`",
    )
    p.add_argument(
        "--texture-study",
        action="store_true",
        help="light consistency of the first model with every bundled texture set",
    )
    p.set_defaults(func=cmd_eval)
