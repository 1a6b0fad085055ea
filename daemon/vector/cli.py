"""`dhi vectorise`, `dhi gap-stats` and `dhi vector-figure` (run in-process, no daemon needed)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp", ".gif"}


def _add_params(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("graph inference (thesis Eqs 3.5-3.9)")
    g.add_argument("--beta", type=float, default=1.8, help="rectangle width β, px (1.8)")
    g.add_argument("--tau", type=float, default=0.35, help="initial threshold τ (0.35)")
    g.add_argument("--lam", type=float, default=0.05, help="threshold step λ (0.05)")
    g.add_argument("--i-max", type=int, default=10, help="feedback iterations; 0 = naive (10)")
    g.add_argument("--naive", action="store_true", help="test all vertex pairs (slow baseline)")
    g.add_argument(
        "--tolerance", type=float, default=0.0, help="simplify strokes to this many px (0: off)"
    )
    g.add_argument(
        "--no-level",
        dest="level",
        action="store_false",
        help="read the page as it is, without evening out uneven paper lighting first",
    )


def _params(args: argparse.Namespace):
    from daemon.vector.graph import VectorParams

    for name, lo, hi in (("beta", 0.5, 20), ("tau", 0, 1), ("lam", 0, 1), ("tolerance", 0, 100)):
        v = getattr(args, name)
        if not lo <= v <= hi:
            raise ValueError(f"--{name} must be in [{lo}, {hi}], got {v}")
    if not 0 <= args.i_max <= 100:
        raise ValueError(f"--i-max must be in [0, 100], got {args.i_max}")
    return VectorParams(
        beta=args.beta,
        tau=args.tau,
        lam=args.lam,
        i_max=args.i_max,
        naive=args.naive,
        tolerance=args.tolerance,
        level=args.level,
    )


def _outputs_for(args: argparse.Namespace, src: Path, folder: bool) -> dict[str, Path]:
    """Where each requested output of ``src`` goes (a file, or a folder in folder mode)."""
    out = {}
    for key, ext in (
        ("json", ".json"),
        ("svg", ".svg"),
        ("gcode", ".gcode"),
        ("masks", "_masks.png"),
        ("overlay", "_overlay.png"),
    ):
        target = getattr(args, key)
        if target:
            out[key] = Path(target) / f"{src.stem}{ext}" if folder else Path(target)
    return out


def _vectorise_one(args: argparse.Namespace, src: Path, folder: bool, profile) -> str:
    from daemon.imageio import load_image
    from daemon.vector import outputs
    from daemon.vector.graph import MAX_PIXELS, to_gray, vectorise

    image = load_image(src, max_pixels=MAX_PIXELS)  # refuse huge images before decoding
    graph = vectorise(image, _params(args), args.segmenter, args.invert)
    targets = _outputs_for(args, src, folder)
    if "json" in targets:
        outputs.write_json(targets["json"], graph.to_json())
    if "svg" in targets:
        outputs.write_svg(targets["svg"], graph, bezier=args.bezier)
    if "masks" in targets:
        outputs.write_masks(targets["masks"], graph.masks)
    if "overlay" in targets:
        outputs.write_overlay(targets["overlay"], to_gray(image, args.invert), graph)
    if "gcode" in targets:
        from daemon.plot.document import Document
        from daemon.plot.pipeline import prepare

        doc = Document.from_strokes(
            [s.astype(np.float64) for s in graph.strokes if len(s) >= 2],
            graph.width,
            graph.height,
            physical=False,
            source=str(src),
        )
        if doc.is_empty:
            raise ValueError("the graph has no strokes, so there is no G-code to write")
        targets["gcode"].parent.mkdir(parents=True, exist_ok=True)
        targets["gcode"].write_text(prepare(doc, profile).program().text())
    for w in graph.warnings:
        print(f"dhi vectorise: warning: {src}: {w}", file=sys.stderr)
    return (
        f"{src}: {len(graph.vertices)} vertices, {len(graph.edges)} edges, "
        f"{len(graph.strokes)} strokes (pen {graph.pen_width:.1f} px, segmenter "
        f"{graph.segmenter}, {graph.timings.get('total', 0) * 1000:.0f} ms)"
    )


def cmd_vectorise(args: argparse.Namespace) -> int:
    from daemon.imageio import ImageError
    from daemon.vector.graph import VectoriseError

    src = Path(args.input)
    if not any(getattr(args, k) for k in ("json", "svg", "gcode", "masks", "overlay")):
        print(
            "dhi vectorise: say what to write: --json, --svg, --gcode, --masks or --overlay",
            file=sys.stderr,
        )
        return 2
    if args.gcode and not args.profile:
        print("dhi vectorise: --gcode needs --profile (see `dhi profiles`)", file=sys.stderr)
        return 2
    profile = None
    if args.gcode:
        from daemon.plot.profiles import ProfileError, load_profile

        try:
            profile = load_profile(args.profile)
        except ProfileError as exc:
            print(f"dhi vectorise: {exc}", file=sys.stderr)
            return 2
    try:
        _params(args)
    except ValueError as exc:
        print(f"dhi vectorise: {exc}", file=sys.stderr)
        return 2
    folder = src.is_dir()
    if folder:
        files = sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            print(
                f"dhi vectorise: {src} has no image files ({', '.join(sorted(IMAGE_SUFFIXES))})",
                file=sys.stderr,
            )
            return 2
    elif not src.exists():
        print(f"dhi vectorise: {src}: no such file or folder", file=sys.stderr)
        return 2
    else:
        files = [src]
    from tqdm import tqdm

    failed = 0
    bar = tqdm(files, unit="image", disable=not folder, file=sys.stderr)
    for f in bar:
        try:
            line = _vectorise_one(args, f, folder, profile)
        except (ImageError, VectoriseError, ValueError) as exc:
            failed += 1
            msg = str(exc) if str(exc).startswith(str(f)) else f"{f}: {exc}"
            (bar.write if folder else print)(f"dhi vectorise: {msg}", file=sys.stderr)
            continue
        except OSError as exc:
            failed += 1
            print(f"dhi vectorise: cannot write output for {f}: {exc.strerror}", file=sys.stderr)
            continue
        if not folder:
            print(line)
    if folder:
        print(f"vectorised {len(files) - failed} of {len(files)} images from {src}")
    return 1 if failed else 0


def cmd_gap_stats(args: argparse.Namespace) -> int:
    from daemon.vector.metrics import gap_statistics, plot_gap_histograms

    try:
        stats = gap_statistics(args.samples, args.betas, args.size, progress=True)
    except ImportError as exc:
        print(f"dhi gap-stats: needs the training package ({exc})", file=sys.stderr)
        return 1
    for beta, (tau_hat, gamma_hat) in stats.items():
        print(
            f"β = {beta:g}: τ̂ median {np.median(tau_hat):.3f} "
            f"[{np.percentile(tau_hat, 5):.3f}, {np.percentile(tau_hat, 95):.3f}], "
            f"γ̂ median {np.median(gamma_hat):.3f}, γ̂ ≤ 0 in {np.mean(gamma_hat <= 0):.1%}"
        )
    path = plot_gap_histograms(stats, Path(args.out))
    print(f"wrote {path}")
    return 0


def cmd_vector_figure(args: argparse.Namespace) -> int:
    from daemon.vector.outputs import feedback_figure

    path, used = feedback_figure(Path(args.out), args.count, args.size, args.masks)
    print(f"wrote {path} (masks from: {used})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "vectorise",
        help="line drawing -> graph, strokes, SVG / G-code",
        description="Vectorise a line drawing (or every image in a folder: then each output "
        "option names a folder).",
    )
    p.add_argument("input", help="an image file, or a folder of images")
    p.add_argument("--json", metavar="OUT", help="graph + strokes as JSON")
    p.add_argument("--svg", metavar="OUT", help="strokes as SVG paths")
    p.add_argument("--bezier", action="store_true", help="smooth SVG paths as Bézier curves")
    p.add_argument("--gcode", metavar="OUT", help="G-code for a pen plotter (needs --profile)")
    p.add_argument("--profile", metavar="P", help="plotter profile for --gcode")
    p.add_argument("--masks", metavar="OUT", help="segmentation masks as PNG (R vertex, G edge)")
    p.add_argument("--overlay", metavar="OUT", help="the graph drawn over the input, PNG")
    p.add_argument("--invert", action="store_true", help="light ink on dark paper")
    p.add_argument(
        "--segmenter",
        choices=("auto", "classical"),
        default="auto",
        help="auto: the U-Net if its weights are installed, else classical skeleton masks",
    )
    _add_params(p)
    p.set_defaults(func=cmd_vectorise)

    p = sub.add_parser(
        "gap-stats", help="thesis Eq. 3.7 / Fig. 3.4: is there a threshold gap on our data?"
    )
    p.add_argument("--samples", type=int, default=1024, help="held-out drawings (1024)")
    p.add_argument("--betas", type=float, nargs="+", default=[3.0, 5.0, 7.0])
    p.add_argument("--size", type=int, default=256, help="canvas size, px (256)")
    p.add_argument("--out", default="docs/img/vector_gap_stats.png")
    p.set_defaults(func=cmd_gap_stats)

    p = sub.add_parser(
        "vector-figure", help="thesis Fig. 3.9: input, naive, i = 5 and i = 10 reconstructions"
    )
    p.add_argument("--out", default="docs/img/vector_feedback.png")
    p.add_argument("--count", type=int, default=6, help="drawings (columns)")
    p.add_argument("--size", type=int, default=256)
    p.add_argument(
        "--masks",
        choices=("auto", "gt", "dropout"),
        default="auto",
        help="auto: the U-Net's masks if installed, else dropout; dropout: ground truth with "
        "simulated segmenter misses; gt: clean ground truth",
    )
    p.set_defaults(func=cmd_vector_figure)
