"""`dhi hatch`: hatch a contour drawing (or a folder of them) for a light direction.

    dhi hatch IN.png --light AZ,EL [--texture NAME|DIR] [--variant sp|dm] [--seed S]
              -o OUT.png [--composite]

OUT.png is an RGBA layer of the input's size whose alpha is the hatching ink; with
`--composite` a second file OUT-composite.png holds the drawing with the layer over it.
IN may be a folder: every image in it is hatched into the folder named by -o, with a
progress bar. By default the work runs in this process through the same `hatch` op the
daemon serves; `--daemon` sends it to a running daemon instead.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp"}


class CliError(Exception):
    pass


def parse_light(text: str) -> tuple[float, float]:
    parts = text.replace(" ", "").split(",")
    if len(parts) != 2:
        raise CliError(f'--light must be "AZIMUTH,ELEVATION" in degrees, e.g. 135,40; got {text!r}')
    try:
        az, el = float(parts[0]), float(parts[1])
    except ValueError:
        raise CliError(f"--light must hold two numbers, e.g. 135,40; got {text!r}") from None
    return az, el


def texture_args(spec: str | None) -> tuple[dict[str, Any], list[tuple[str, np.ndarray]]]:
    """A bundled set name -> the `texture` arg; a folder -> the four tone buffers."""
    if spec is None:
        return {}, []
    p = Path(spec)
    if not p.is_dir():
        return {"texture": spec}, []
    from daemon.hatch.tam import load_texture_set

    try:
        tex = np.asarray(load_texture_set(str(p)), np.uint8)
    except Exception as exc:  # noqa: BLE001 - tam names what is wrong with the folder
        raise CliError(f"texture folder {p}: {exc}") from None
    from daemon.hatch.ops import TEXTURE_BUFFERS

    return {}, [(name, tex[i][:, :, None]) for i, name in enumerate(TEXTURE_BUFFERS)]


def run_local(args: dict[str, Any], buffers: list[tuple[str, np.ndarray]]) -> tuple[dict, dict]:
    """Run the registered `hatch` handler in this process (same validation as the daemon)."""
    import daemon.hatch.ops  # noqa: F401 - registers the op and loads the models
    from daemon.ops import REGISTRY, Job

    job = Job("cli", "hatch", args, dict(buffers))
    res = REGISTRY["hatch"].handler(job)
    return res.result, dict(res.buffers)


def run_daemon(
    ns: argparse.Namespace, args: dict[str, Any], buffers: list[tuple[str, np.ndarray]]
) -> tuple[dict, dict]:
    from daemon.client import Client

    with Client(ns.endpoint, timeout=ns.timeout) as client:
        reply = client.call("hatch", args, buffers=buffers)
    return reply.result, dict(reply.buffers)


def hatch_file(ns: argparse.Namespace, src: Path, dst: Path, extra: dict, tex_buffers: list) -> str:
    from daemon.hatch.infer import composite
    from daemon.imageio import load_image, save_png, to_gray_on_white

    image = load_image(src)
    args = {
        "azimuth": ns.light[0],
        "elevation": ns.light[1],
        "seed": ns.seed,
        **extra,
    }
    if ns.variant:
        args["variant"] = ns.variant
    if ns.resolution:
        args["resolution"] = ns.resolution
    if ns.texture_scale:
        args["texture_scale"] = ns.texture_scale
    buffers = [("image", image), *tex_buffers]
    result, out = run_daemon(ns, args, buffers) if ns.daemon else run_local(args, buffers)
    layer = np.asarray(out["layer"])
    try:
        dst.parent.mkdir(parents=True, exist_ok=True)
        save_png(dst, layer)
        if ns.composite:
            comp = composite(to_gray_on_white(image), layer)
            save_png(dst.with_name(dst.stem + "-composite.png"), comp[:, :, None])
    except OSError as exc:
        raise CliError(f"cannot write {dst}: {exc.strerror or exc}; choose another -o") from None
    for warning in result.get("warnings") or []:
        print(f"dhi hatch: warning: {warning}", file=sys.stderr)
    return "empty canvas, nothing to hatch" if result.get("empty") else f"{result['ms']} ms"


def cmd_hatch(ns: argparse.Namespace) -> int:
    from daemon.client import DHIError
    from daemon.imageio import ImageError
    from daemon.protocol import ProtocolError

    try:
        ns.light = parse_light(ns.light)
        extra, tex_buffers = texture_args(ns.texture)
        src = Path(ns.input)
        if src.is_dir():
            files = sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise CliError(f"{src} holds no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
            out_dir = Path(ns.output)
            if out_dir.suffix.lower() in IMAGE_SUFFIXES:
                raise CliError(f"IN is a folder, so -o must be a folder too, not {out_dir}")
            from tqdm import tqdm

            failed = 0
            for f in tqdm(files, desc="dhi hatch", unit="image"):
                try:
                    hatch_file(ns, f, out_dir / f"{f.stem}.png", extra, tex_buffers)
                except (ImageError, ProtocolError, DHIError) as exc:
                    failed += 1
                    print(f"dhi hatch: {f}: {getattr(exc, 'message', exc)}", file=sys.stderr)
            print(f"hatched {len(files) - failed} of {len(files)} images into {out_dir}")
            return 1 if failed else 0
        if not src.exists():
            raise CliError(f"{src}: no such file or folder")
        note = hatch_file(ns, src, Path(ns.output), extra, tex_buffers)
        print(f"wrote {ns.output} ({note})")
        return 0
    except CliError as exc:
        print(f"dhi hatch: {exc}", file=sys.stderr)
        return 2
    except (ImageError, ProtocolError, DHIError) as exc:
        print(f"dhi hatch: {getattr(exc, 'message', exc)}", file=sys.stderr)
        return 1


def register(sub: argparse._SubParsersAction) -> None:
    from daemon.cli import add_client_args

    p = sub.add_parser(
        "hatch",
        help="complete a contour drawing with hatching and cast shadow",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("input", metavar="IN", help="contour drawing (PNG, …) or a folder of them")
    p.add_argument(
        "--light",
        required=True,
        metavar="AZ,EL",
        help="light azimuth and elevation in degrees (0 = from the right, 90 = from behind)",
    )
    p.add_argument("--texture", metavar="NAME|DIR", help="bundled texture set or a folder")
    p.add_argument(
        "--variant", help="model variant: sp, dm or se (default: SP where shipped, else DM)"
    )
    p.add_argument("--seed", type=int, default=0, help="texture window and noise seed")
    p.add_argument("--resolution", type=int, help="working pixels per frame side (tiles above)")
    p.add_argument(
        "--texture-scale", type=float, help="canvas pixels per texture pixel (default: as trained)"
    )
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="output PNG or folder")
    p.add_argument("--composite", action="store_true", help="also write OUT-composite.png")
    p.add_argument("--daemon", action="store_true", help="use a running daemon")
    add_client_args(p)
    p.set_defaults(func=cmd_hatch)
