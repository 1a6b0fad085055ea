"""`dhi synth` and `dhi synth-preview`: the SHAD3S data synthesis commands."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from blender_scripts.grammar import (
    ORIENTATIONS,
    PRIMITIVES,
    GrammarConfig,
    GrammarError,
    parse_pmf,
)


def _subsets(text: str) -> list[int]:
    """'3', '1-6' or '1,2,5' -> sorted unique subsets, each in 1..6."""
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                out.update(range(a, b + 1))
            else:
                out.add(int(part))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"--subset {text!r}: give K in 1..6, a range like 1-6 or a list like 1,3,5"
            ) from None
    bad = sorted(k for k in out if not 1 <= k <= 6)
    if bad or not out:
        raise argparse.ArgumentTypeError(
            f"--subset {text!r}: K (the most solids per composite) must be in 1..6, got {bad or 'nothing'}"
        )
    return sorted(out)


def _shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/", 1))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--shard {text!r}: use i/n, e.g. 0/4 (shard i of n, 0-based)"
        ) from None
    if n < 1 or not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"--shard {text!r}: need 0 <= i < n, got i={i}, n={n}")
    return i, n


def _positive(name: str, lo: int, hi: int):
    def conv(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"--{name} {text!r} is not an integer") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"--{name} must be in {lo}..{hi}, got {v}")
        return v

    return conv


def _light(text: str) -> tuple[float, float]:
    """'AZ,EL' in degrees (daemon.hatch.light's convention) -> a checked fixed light."""
    from daemon.hatch.light import check_angles

    parts = text.replace(" ", "").split(",")
    try:
        if len(parts) != 2:
            raise ValueError(f"give AZIMUTH,ELEVATION in degrees, e.g. 135,40; got {text!r}")
        return check_angles(float(parts[0]), float(parts[1]))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def cmd_progressive(args: argparse.Namespace) -> int:
    from daemon.cli import main
    from training.hatch_data.progressive import synth_commands

    for argv in synth_commands(args.out, args.scenes, args.poses, args.size, args.workers):
        argv += ["--blender", args.blender] if args.blender else []
        argv += ["--quiet"] if args.quiet else []
        print(f"dhi {' '.join(argv)}", flush=True)
        code = main(argv)
        if code:
            return code
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from daemon.hatch.tam import TEXTURE_SETS, TextureError, load_texture_set
    from training.hatch_data import manifest
    from training.hatch_data.blender import BlenderError, find_blender
    from training.hatch_data.synth import SynthConfig, SynthError, run, stage_summary

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    out = Path(args.out)
    if args.merge:
        if not out.is_dir():
            print(f"dhi synth: {out} is not a folder", file=sys.stderr)
            return 2
        count = manifest.merge(out)
        print(f"{out}/manifest.jsonl: {count} samples")
        return 0
    try:
        grammar: dict = {"symmetry_rate": args.symmetry_rate, "union_rate": args.union_rate}
        if args.pmf:
            grammar["primitive_pmf"] = parse_pmf(args.pmf, PRIMITIVES, "primitive")
        if args.orientation_pmf:
            grammar["orientation_pmf"] = parse_pmf(
                args.orientation_pmf, ORIENTATIONS, "orientation"
            )
        GrammarConfig(max_solids=max(args.subset), **grammar)
    except GrammarError as exc:
        print(f"dhi synth: {exc}", file=sys.stderr)
        return 2
    textures = args.texture or list(TEXTURE_SETS)
    try:
        for t in textures:
            load_texture_set(t)
    except TextureError as exc:
        print(f"dhi synth: {exc}", file=sys.stderr)
        return 2
    try:
        blender = find_blender(args.blender)
    except BlenderError as exc:
        print(f"dhi synth: {exc}", file=sys.stderr)
        return 3
    cfg = SynthConfig(
        out=out,
        subsets=args.subset,
        scenes=args.scenes,
        poses=args.poses,
        size=args.size,
        samples=args.samples,
        seed=args.seed,
        shard=args.shard[0],
        shards=args.shard[1],
        workers=args.workers,
        textures=textures,
        background=args.background,
        shadows=args.shadows == "on",
        grammar=grammar,
        test_fraction=args.test_fraction,
        first_scene=args.first_scene,
        work_dir=Path(args.work_dir) if args.work_dir else None,
        light=args.light,
    )
    bar = tqdm(
        total=0, unit="sample", desc=f"synth shard {cfg.shard}/{cfg.shards}", disable=args.quiet
    )
    try:
        result = run(cfg, blender, bar)
    except SynthError as exc:
        bar.close()
        print(f"dhi synth: {exc}", file=sys.stderr)
        return 4
    except KeyboardInterrupt:
        bar.close()
        print("dhi synth: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    bar.close()
    stages = stage_summary(result["timings"])
    failed = result.get("failed_scenes") or []
    print(
        f"{out}: {result['written']} new samples ({result['done_before']} were done), "
        f"{result['count']} in manifest.jsonl"
        + (
            f"; {len(failed)} scenes had only degenerate composites: {', '.join(failed)}"
            if failed
            else ""
        )
    )
    if stages:
        print(
            "mean seconds per sample: " + ", ".join(f"{k[:-2]} {v:.3f}" for k, v in stages.items())
        )
    return 0


def cmd_preview(args: argparse.Namespace) -> int:
    from daemon.imageio import ImageError
    from training.hatch_data.preview import PreviewError, write_preview

    root = Path(args.dir)
    if not root.is_dir():
        print(
            f"dhi synth-preview: {root} is not a folder; give a dataset made by `dhi synth`",
            file=sys.stderr,
        )
        return 2
    try:
        path = write_preview(root, Path(args.out), args.rows, args.cell, args.seed)
    except (PreviewError, ImageError, OSError) as exc:
        print(f"dhi synth-preview: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synth",
        help="synthesise SHAD3S hatching data with Blender",
        description="Render SHAD3S samples (contour, gnomon hint, masks, TAM sketch) with "
        "Blender's Cycles on the CPU. Resumable: rerun the same command to continue.",
    )
    p.add_argument(
        "--subset",
        type=_subsets,
        required=True,
        metavar="K",
        help="most solids per composite: 1..6, 1-6 or 1,3",
    )
    p.add_argument(
        "--scenes",
        type=_positive("scenes", 1, 10**6),
        default=8,
        help="scenes per subset (default 8)",
    )
    p.add_argument(
        "--poses",
        type=_positive("poses", 1, 4096),
        default=4,
        help="camera poses (each with its own light) per scene",
    )
    p.add_argument("--out", required=True, help="dataset folder (created; shared by all shards)")
    p.add_argument(
        "--shard",
        type=_shard,
        default=(0, 1),
        metavar="i/n",
        help="render shard i of n (default 0/1)",
    )
    p.add_argument(
        "--workers",
        type=_positive("workers", 1, 256),
        default=1,
        help="Blender processes (default 1)",
    )
    p.add_argument(
        "--size",
        type=_positive("size", 32, 2048),
        default=256,
        help="image side in pixels (default 256)",
    )
    p.add_argument(
        "--samples",
        type=_positive("samples", 1, 1024),
        default=4,
        help="Cycles samples per pixel (anti-aliasing; default 4)",
    )
    p.add_argument("--seed", type=int, default=0, help="run seed: same seed, same images")
    p.add_argument(
        "--first-scene",
        type=_positive("first-scene", 0, 10**7),
        default=0,
        help="number of the first scene (to extend a dataset)",
    )
    p.add_argument(
        "--texture",
        action="append",
        metavar="NAME|DIR",
        help="texture set (repeatable): a catalogue name or a folder with tone1..tone4; default: the whole catalogue",
    )
    p.add_argument(
        "--background",
        choices=("white", "hatched"),
        default="white",
        help="DM:WB variant (default white)",
    )
    p.add_argument(
        "--shadows",
        choices=("on", "off"),
        default="on",
        help="SP:WS variant: ground shadows in the sketch (default on)",
    )
    p.add_argument(
        "--pmf", help=f"primitive PMF over {','.join(PRIMITIVES)}: six values or name=value pairs"
    )
    p.add_argument(
        "--light",
        type=_light,
        metavar="AZ,EL",
        help="one fixed camera-relative light for every pose (default: a random one per pose)",
    )
    p.add_argument("--orientation-pmf", help=f"orientation PMF over {','.join(ORIENTATIONS)}")
    p.add_argument(
        "--symmetry-rate",
        type=float,
        default=0.5,
        help="Bernoulli rate f of symmetric pairs (default 0.5)",
    )
    p.add_argument(
        "--union-rate",
        type=float,
        default=0.7,
        help="probability of ∪ (else −) at each node (default 0.7)",
    )
    p.add_argument(
        "--test-fraction",
        type=float,
        default=0.1,
        help="fraction of scenes in the test split (default 0.1)",
    )
    p.add_argument("--blender", help="Blender executable (default $DHI_BLENDER or blender on PATH)")
    p.add_argument(
        "--work-dir", help="scratch folder for Blender's passes (default: the system temp dir)"
    )
    p.add_argument(
        "--merge", action="store_true", help="only rebuild manifest.jsonl from the shard manifests"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_synth)

    q = sub.add_parser(
        "synth-preview", help="a Fig. 4.4 grid (CNT ILL HI MID SHA SHW SK DIF) of a dataset"
    )
    q.add_argument("dir", help="dataset folder made by `dhi synth`")
    q.add_argument("--out", default="synth_preview.png", help="PNG to write")
    q.add_argument("--rows", type=_positive("rows", 1, 64), default=6)
    q.add_argument("--cell", type=_positive("cell", 32, 512), default=128)
    q.add_argument("--seed", type=int, default=0)
    q.set_defaults(func=cmd_preview)

    r = sub.add_parser(
        "synth-progressive",
        help="the five held-out sets of Fig. 4.8's progressive study (POSE ... ALL)",
        description="Render POSE, POSE+LIT, POSE+LIT+SHAP, TXR and ALL (thesis §4.7.1) under "
        "OUT, one folder each, every scene held out; then `dhi eval-hatch --progressive OUT`. "
        "Resumable like `dhi synth`.",
    )
    r.add_argument("--out", required=True, help="study folder (created)")
    r.add_argument("--scenes", type=_positive("scenes", 1, 10**5), default=16, help="per set")
    r.add_argument("--poses", type=_positive("poses", 1, 4096), default=4, help="per scene")
    r.add_argument("--size", type=_positive("size", 32, 2048), default=128)
    r.add_argument("--workers", type=_positive("workers", 1, 256), default=1)
    r.add_argument("--blender", help="Blender executable (default $DHI_BLENDER or blender on PATH)")
    r.add_argument("--quiet", action="store_true", help="no progress bars")
    r.set_defaults(func=cmd_progressive)
