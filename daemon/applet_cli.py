"""`dhi applet`: the Tk light, texture and result window that sits beside GIMP."""

from __future__ import annotations

import argparse
import os
import sys


def cmd_applet(args: argparse.Namespace) -> int:
    if not os.environ.get("DISPLAY") and sys.platform.startswith("linux"):
        print(
            "dhi applet: no X display (DISPLAY is not set). Run it from a desktop session, "
            "or start a virtual one, e.g. `xvfb-run dhi applet`.",
            file=sys.stderr,
        )
        return 2
    try:
        import tkinter  # noqa: F401 - imported here so the rest of the CLI needs no Tk
    except ImportError as exc:
        print(
            f"dhi applet: Tk is not available to this Python ({exc}). On Debian install "
            "python3-tk (or a Python built with Tk 8.6).",
            file=sys.stderr,
        )
        return 2
    from tk_applet.app import run_applet

    return run_applet(endpoint=args.endpoint, timeout=args.timeout)


def register(sub: argparse._SubParsersAction) -> None:
    from daemon.cli import add_client_args

    p = sub.add_parser(
        "applet",
        help="open the Tk applet: light, texture, model and result window",
        description="Pick the light on a dial with a live gnomon preview, choose a texture set "
        "and model variant, and hatch the contour GIMP last sent (or a PNG). The settings are "
        "shared with the GIMP plug-in through the daemon.",
    )
    add_client_args(p)
    p.set_defaults(func=cmd_applet, timeout=300.0)
