"""`dhi train-seg`, `dhi eval-seg` and `dhi preview-lines`: the segmentation training commands."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def _fail(cmd: str, message: str) -> int:
    print(f"dhi {cmd}: {message}", file=sys.stderr)
    return 2


def run_train(config: str, fresh: bool = False, quiet: bool = False) -> int:
    from training.seg.checkpoint import CheckpointError
    from training.seg.config import ConfigError, load_config
    from training.seg.data import DataConfigError
    from training.seg.train import TrainingStopped, train

    try:
        cfg = load_config(config)
        out = Path(cfg.run.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(cfg.as_json(), indent=2))
        best = train(cfg, fresh=fresh, quiet=quiet)
    except (ConfigError, DataConfigError, CheckpointError) as exc:
        return _fail("train-seg", str(exc))
    except TrainingStopped as exc:
        print(f"dhi train-seg: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        return 130
    if not quiet and os.environ.get("RANK", "0") == "0":
        shown = {k: round(v, 4) for k, v in best.items() if isinstance(v, float)}
        print(f"best validation: {json.dumps(shown)} (step {best.get('step')})")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    return run_train(args.config, args.fresh)


def cmd_eval(args: argparse.Namespace) -> int:
    from training.seg.evaluate import run_eval

    return run_eval(args)


def cmd_preview(args: argparse.Namespace) -> int:
    from training.lines.preview import run_preview

    return run_preview(args)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-seg", help="train the vertex/edge segmentation U-Net")
    p.add_argument("--config", required=True, help="training/seg/configs/<name>.toml")
    p.add_argument(
        "--fresh", action="store_true", help="discard the run's checkpoints and start over"
    )
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval-seg", help="evaluate segmentation nets on the held-out split")
    p.add_argument(
        "models",
        nargs="*",
        help="checkpoints (.pt from train-seg) or shipped weights names (default: seg)",
    )
    p.add_argument("--split", default="test", choices=["train", "val", "test"])
    p.add_argument("--per-source", type=int, default=100, help="samples per source (default 100)")
    p.add_argument("--sources", default="hershey,kanjivg,doodle")
    p.add_argument("--out", default="out/eval-seg", help="folder for the table, JSON and grid PNG")
    p.add_argument("--budget", default="", help="training budget to print under the table")
    p.add_argument("--grid", type=int, default=6, help="columns of the qualitative grid (0 = none)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument(
        "--faint-ink",
        type=float,
        default=0.0,
        help="share of the drawings rendered in faint ink, a light pencil (default 0: the split "
        "as it is)",
    )
    p.add_argument(
        "--uneven-light",
        type=float,
        default=0.0,
        help="share of the drawings photographed under a lamp, then levelled as the vectoriser "
        "levels a page (default 0)",
    )
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser(
        "preview-lines", help="write a grid PNG of training inputs and labels (Fig. 3.5)"
    )
    p.add_argument("--out", default="out/preview-lines.png")
    p.add_argument("--split", default="train", choices=["train", "val", "test"])
    p.add_argument("--per-source", type=int, default=4)
    p.add_argument("--sources", default="hershey,kanjivg,doodle")
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-augment", action="store_true")
    p.set_defaults(func=cmd_preview)
