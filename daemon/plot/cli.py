"""`dhi gcode`, `dhi svg`, `dhi plot`, `dhi plot-preview` and `dhi profiles`."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path
from typing import Any

from daemon.plot.document import DocumentError
from daemon.plot.optimise import ORDERS, OptimiseError, OptimiseOptions
from daemon.plot.placement import Placement
from daemon.plot.profiles import ProfileError, list_profiles, load_profile, user_dirs
from daemon.plot.readers import read_path

INPUT_ERRORS = (DocumentError, ProfileError, OptimiseError)


def _add_prepare_args(p: argparse.ArgumentParser, default_profile: str) -> None:
    p.add_argument("input", help="drawing: the vectoriser's graph JSON, SVG or G-code")
    p.add_argument("--profile", default=default_profile, help=f"machine profile (default {default_profile}; see `dhi profiles`)")  # fmt: skip
    g = p.add_argument_group("placement")
    g.add_argument("--fit", action="store_true", help="scale the drawing into the profile's box")
    g.add_argument("--scale", type=float, default=1.0, help="scale factor applied first")
    g.add_argument("--margin", type=float, default=None, help="margin inside the box, mm")
    g.add_argument("--tolerance", type=float, default=0.05, help="SVG curve flattening, mm")
    o = p.add_argument_group("optimisation")
    o.add_argument("--order", choices=ORDERS, default="2opt", help="stroke ordering (default 2opt)")
    o.add_argument("--no-reverse", action="store_true", help="never draw a stroke backwards")
    o.add_argument("--no-dedupe", action="store_true", help="keep segments drawn twice")
    o.add_argument(
        "--merge", type=float, default=0.05, help="join ends closer than this, mm (0: off)"
    )
    o.add_argument("--simplify", type=float, default=0.02, help="simplify tolerance, mm (0: off)")
    o.add_argument(
        "--min-gap", type=float, default=0.2, help="draw over pen-up gaps shorter than this, mm"
    )
    o.add_argument("--no-optimise", action="store_true", help="keep the input's strokes and order")
    p.add_argument("--stats", action="store_true", help="print statistics before and after")


def _options(args: argparse.Namespace) -> OptimiseOptions:
    if args.no_optimise:
        return OptimiseOptions(
            dedupe=False, merge_tolerance=0, simplify_tolerance=0, order="none", min_gap=0
        )
    for name in ("merge", "simplify", "min_gap"):
        if getattr(args, name) < 0:
            raise OptimiseError(f"--{name.replace('_', '-')} must be >= 0")
    return OptimiseOptions(
        dedupe=not args.no_dedupe,
        merge_tolerance=args.merge,
        simplify_tolerance=args.simplify,
        order=args.order,
        reverse=not args.no_reverse,
        min_gap=args.min_gap,
    )


def _prepare(args: argparse.Namespace):
    from daemon.plot.pipeline import input_key, prepare

    if args.tolerance <= 0:
        raise DocumentError("--tolerance must be positive (mm)")
    profile = load_profile(args.profile)
    doc = read_path(args.input, tolerance=args.tolerance)
    how = Placement(scale=args.scale, fit=args.fit, margin=args.margin)
    opts = _options(args)
    prepared = prepare(doc, profile, how, opts)
    prepared.input_key = input_key(Path(args.input).read_bytes(), profile, how, opts)
    if args.stats:
        print(f"before: {prepared.before.table()}", file=sys.stderr)
        print(f"after:  {prepared.after.table()}", file=sys.stderr)
        print(f"(optimised in {prepared.optimise_s:.2f} s)", file=sys.stderr)
    return prepared


def _write(out: str, text: str) -> None:
    if out == "-":
        sys.stdout.write(text)
    else:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text, encoding="utf-8")


def cmd_gcode(args: argparse.Namespace) -> int:
    try:
        prepared = _prepare(args)
        program = prepared.program()
        _write(args.output, program.text())
    except INPUT_ERRORS as exc:
        print(f"dhi gcode: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"dhi gcode: cannot write {args.output}: {exc.strerror}", file=sys.stderr)
        return 1
    if args.output != "-":
        print(f"wrote {args.output}: {len(program.lines)} lines; {prepared.after.table()}")
    return 0


def cmd_svg(args: argparse.Namespace) -> int:
    try:
        prepared = _prepare(args)
        _write(args.output, prepared.svg())
    except INPUT_ERRORS as exc:
        print(f"dhi svg: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"dhi svg: cannot write {args.output}: {exc.strerror}", file=sys.stderr)
        return 1
    if args.output != "-":
        print(f"wrote {args.output}: {prepared.after.table()}")
    return 0


def cmd_preview(args: argparse.Namespace) -> int:
    from daemon.plot.preview import render_preview

    try:
        prepared = _prepare(args)
        render_preview(prepared.placed, prepared.profile, Path(args.output), prepared.home)
    except INPUT_ERRORS as exc:
        print(f"dhi plot-preview: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.output}: {prepared.after.table()}")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from daemon.plot.grbl import Control, GrblError, Progress
    from daemon.plot.plotjob import PlotOptions, plot_program

    try:
        prepared = _prepare(args)
        program = prepared.program()
    except INPUT_ERRORS as exc:
        print(f"dhi plot: {exc}", file=sys.stderr)
        return 2
    if prepared.profile.format != "gcode":
        print(f"dhi plot: profile {prepared.profile.name!r} makes SVG; pick a G-code profile", file=sys.stderr)  # fmt: skip
        return 2
    control = Control()
    paused = [False]

    def on_int(_sig: int, _frame: Any) -> None:
        if control.want_stop:
            raise KeyboardInterrupt
        print(
            "\nstopping safely (feed hold, reset, pen up); Ctrl-C again to abort", file=sys.stderr
        )
        control.stop("interrupted with Ctrl-C")

    def on_tstp(_sig: int, _frame: Any) -> None:
        paused[0] = not paused[0]
        (control.pause if paused[0] else control.resume)()
        print(f"\n{'paused (Ctrl-Z resumes)' if paused[0] else 'resumed'}", file=sys.stderr)

    bars: list[Any] = []  # the bar appears once the machine has answered

    def on_connected(_streamer: Any) -> None:
        bars.append(
            tqdm(
                total=len(program.lines),
                unit="line",
                desc="plot",
                dynamic_ncols=True,
                disable=args.quiet,
            )
        )

    def on_progress(p: Progress) -> None:
        if not bars:
            return
        bar = bars[0]
        bar.n = p.acked
        eta = "?" if p.eta is None else f"{int(p.eta // 60)}:{int(p.eta % 60):02d}"
        bar.set_postfix_str(f"{p.state} eta {eta}", refresh=False)
        bar.refresh()

    old_int = signal.signal(signal.SIGINT, on_int)
    old_tstp = signal.signal(signal.SIGTSTP, on_tstp) if hasattr(signal, "SIGTSTP") else None
    try:
        opts = PlotOptions(
            port=args.port,
            baud=args.baud,
            mode=args.mode,
            rx_buffer=args.rx_buffer,
            margin=args.rx_margin,
            resume=args.resume,
            unlock=args.unlock,
            banner_timeout=args.banner_timeout,
        )
        result = plot_program(
            program, opts, control, on_progress, str(args.input), on_connected, prepared.input_key
        )
    except GrblError as exc:
        for bar in bars:
            bar.close()
        print(f"dhi plot: {exc}", file=sys.stderr)
        if bars:  # it had started: the stream ended with a safe stop
            print("  the pen was lifted; continue later with --resume", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGINT, old_int)
        if old_tstp is not None:
            signal.signal(signal.SIGTSTP, old_tstp)
    for bar in bars:
        bar.n = result.acked
        bar.close()
    print(f"plotted {result.acked}/{result.total} lines in {result.elapsed:.1f} s on {args.port}")
    return 0


def cmd_profiles(args: argparse.Namespace) -> int:
    if args.show:
        try:
            prof = load_profile(args.show)
        except ProfileError as exc:
            print(f"dhi profiles: {exc}", file=sys.stderr)
            return 2
        print(Path(prof.source).read_text(encoding="utf-8"))
        return 0
    for name, origin, prof in list_profiles():
        if isinstance(prof, ProfileError):
            print(f"  {name:<14} {origin:<8} BROKEN: {prof}")
            continue
        box = f"{prof.box[0]:g}x{prof.box[1]:g} mm at ({prof.origin[0]:g}, {prof.origin[1]:g})"
        print(f"  {name:<14} {origin:<8} {prof.format:<6} {box:<28} {prof.description}")
    print(f"user profiles folder: {user_dirs()[0]} (a .toml there may `extends` a bundled one)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gcode", help="write G-code for a machine profile")
    _add_prepare_args(p, "grbl-servo")
    p.add_argument("-o", "--output", required=True, help="output .gcode file ('-' for stdout)")
    p.set_defaults(func=cmd_gcode)

    p = sub.add_parser("svg", help="write a plotter SVG (mm units) for a profile")
    _add_prepare_args(p, "dobot-svg")
    p.add_argument("-o", "--output", required=True, help="output .svg file ('-' for stdout)")
    p.set_defaults(func=cmd_svg)

    p = sub.add_parser("plot-preview", help="render the stroke order (pen-up moves faint) to PNG")
    _add_prepare_args(p, "grbl-servo")
    p.add_argument("-o", "--output", required=True, help="output .png file")
    p.set_defaults(func=cmd_preview)

    p = sub.add_parser("plot", help="stream a drawing to a GRBL 1.1 plotter")
    _add_prepare_args(p, "grbl-servo")
    p.add_argument("--port", required=True, help="serial device, socket://HOST:PORT or fakegrbl://")
    p.add_argument("--baud", type=int, default=115200)
    p.add_argument("--resume", action="store_true", help="continue an interrupted plot at its last acknowledged line")  # fmt: skip
    p.add_argument("--unlock", action="store_true", help="clear an alarm lock with $X at start")
    p.add_argument("--mode", choices=["count", "response"], default="count", help="character counting (default) or send-response")  # fmt: skip
    p.add_argument("--rx-buffer", type=int, default=128, help="controller RX buffer, bytes")
    p.add_argument("--rx-margin", type=int, default=3, help="bytes of the RX buffer left free")
    p.add_argument(
        "--banner-timeout", type=float, default=10.0, help="seconds to wait for 'Grbl 1.1'"
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("profiles", help="list machine profiles (bundled and user)")
    p.add_argument("--show", metavar="NAME", help="print one profile's TOML")
    p.set_defaults(func=cmd_profiles)


def main(argv: list[str] | None = None) -> int:
    """The plotting commands alone (`python -m daemon.plot.cli`), without the other features."""
    parser = argparse.ArgumentParser(prog="dhi", description="DHI plotting commands")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
