"""The `dhi` command line: a thin shell over the feature modules.

Each module in COMMAND_MODULES exposes `register(subparsers)`, adding its
subcommands with `set_defaults(func=...)`; `func(args)` returns an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from typing import Any

from daemon import __version__
from daemon.protocol import Limits

# Modules that add subcommands. Each feature adds its own line.
COMMAND_MODULES: list[str] = [
    "daemon.applet_cli",
    "daemon.gimp_install",
    "daemon.hatch.cli",
    "training.hatch.cli",
    "daemon.studio_cli",
    "training.hatch_data.cli",
    "training.cli_seg",
    "daemon.plot.cli",
    "daemon.vector.cli",
]


def _client(args: argparse.Namespace):
    from daemon.client import Client

    return Client(
        args.endpoint,
        timeout=args.timeout,
        server_key=getattr(args, "server_key", None),
        client_key=getattr(args, "client_key", None),
        compress=getattr(args, "compress", None),
    )


def cmd_serve(args: argparse.Namespace) -> int:
    from daemon import logs
    from daemon.server import run_server
    from daemon.studio_cli import serve_options

    logs.setup(args.log_level)
    limits = Limits(
        max_pixels=args.max_pixels,
        max_message_bytes=args.max_message_mb * 1024 * 1024,
        max_jobs_per_client=args.max_jobs_per_client,
        max_jobs_total=args.max_jobs_total or Limits().max_jobs_total,
    )
    return run_server(args.bind, args.workers, limits, serve_options(args))


def query_daemon(args: argparse.Namespace, method: str) -> tuple[Any, str] | None:
    """Call `Client.<method>()` with the command's connection options.

    Returns (result, endpoint), or prints the daemon's error (which says how to start one)
    and returns None, so every command that asks the daemon something fails the same way."""
    from daemon.client import DHIError

    try:
        with _client(args) as client:
            return getattr(client, method)(), client.endpoint
    except DHIError as exc:
        print(f"dhi {args.command}: {exc.message}", file=sys.stderr)
        return None


def cmd_ping(args: argparse.Namespace) -> int:
    answer = query_daemon(args, "ping")
    if answer is None:
        return 1
    result, endpoint = answer
    print(f"DHI daemon {result['version']} (protocol {result['protocol']}) at {endpoint}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    answer = query_daemon(args, "info")
    if answer is None:
        return 1
    info = answer[0]
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(
        f"DHI daemon {info['version']} (protocol {info['protocol']}) at {info['endpoint']}, "
        f"{info['workers']} workers, {info['jobs_in_flight']} jobs in flight"
    )
    print("operations:")
    for op in info["operations"]:
        print(f"  {op['name']:<14} {op['summary']}")
    print("models:")
    for m in info["models"] or [
        {"name": "(none loaded)", "variant": "", "available": True, "sha256": "", "reason": ""}
    ]:
        state = "ok" if m["available"] else f"UNAVAILABLE: {m['reason']}"
        print(f"  {m['name']:<14} {m['variant']:<6} {(m['sha256'] or '')[:12]:<13} {state}")
    backends = info.get("backends") or {}
    if backends:
        native = backends.get("cpu_bf16_native")
        note = "" if native is None else f" (bf16 in hardware: {'yes' if native else 'no'})"
        print(
            f"backends: segmentation {backends.get('segmentation')}, "
            f"hatching {backends.get('hatching')}{note}"
        )
    print("limits:")
    for key, value in info["limits"].items():
        print(f"  {key:<20} {value}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from daemon.server import default_endpoint

    parser = argparse.ArgumentParser(prog="dhi", description="DHI: Deeply Hatch It.")
    parser.add_argument("--version", action="version", version=f"dhi {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    defaults = Limits()
    p = sub.add_parser("serve", help="run the daemon in the foreground")
    p.add_argument(
        "--bind",
        default=None,
        help=f"endpoint to bind (default $DHI_ENDPOINT or {default_endpoint()})",
    )
    p.add_argument("--workers", type=int, default=2, help="worker threads for jobs (default 2)")
    p.add_argument("--max-pixels", type=int, default=defaults.max_pixels)
    p.add_argument(
        "--max-message-mb", type=int, default=defaults.max_message_bytes // (1024 * 1024)
    )
    p.add_argument("--max-jobs-per-client", type=int, default=defaults.max_jobs_per_client)
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    importlib.import_module("daemon.studio_cli").add_serve_args(p)
    p.set_defaults(func=cmd_serve)

    for name, func, helptext in (
        ("ping", cmd_ping, "check that a daemon answers"),
        ("info", cmd_info, "list operations, models and limits"),
    ):
        p = sub.add_parser(name, help=helptext)
        add_client_args(p)
        if name == "info":
            p.add_argument("--json", action="store_true", help="print the raw JSON")
        p.set_defaults(func=func)

    for mod in COMMAND_MODULES:
        importlib.import_module(mod).register(sub)
    return parser


def add_client_args(p: argparse.ArgumentParser) -> None:
    """The options every command that talks to the daemon shares."""
    p.add_argument("--endpoint", default=None, help="daemon endpoint (default $DHI_ENDPOINT)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for a reply")
    p.add_argument("--server-key", default=None, help="the daemon's server.key (CURVE, remote)")
    p.add_argument("--client-key", default=None, help="your NAME.key_secret (CURVE, remote)")
    p.add_argument(
        "--compress",
        choices=["auto", "zstd", "zlib", "off"],
        default=None,
        action=_CompressAction,
        help="compress image buffers (default $DHI_COMPRESS or the config's; auto: remote only)",
    )


class _CompressAction(argparse.Action):
    """--compress also sets $DHI_COMPRESS, so every Client this command builds uses it."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:  # noqa: ANN001
        os.environ["DHI_COMPRESS"] = str(values)
        setattr(namespace, self.dest, values)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
