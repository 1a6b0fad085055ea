"""Studio-mode commands: `dhi keys new|authorise|show`, `dhi stats`, and the `dhi serve`
options for devices, CURVE, worker processes, batching and queues."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from daemon import security

# On a GPU a forward pass of 8 costs little more than one of 1. On a CPU the hatching
# generator is compute-bound (ONNX Runtime: 15.6 ms per 128-px sample alone, 14.0 in a
# batch of 8), so waiting for batch-mates and answering them in lock-step costs more than
# it saves: batching is off there unless asked for.
DEFAULT_GPU_BATCH = 8


def add_serve_args(p: argparse.ArgumentParser) -> None:
    """Options added to the `dhi serve` parser (daemon/cli.py)."""
    g = p.add_argument_group("studio mode")
    g.add_argument(
        "--device",
        default="cpu",
        help="where models run: cpu (default), cuda, cuda:N, or auto (cuda if present)",
    )
    g.add_argument(
        "--curve-dir",
        type=Path,
        default=None,
        help="CURVE key folder (server.key_secret + authorised_clients/); required for "
        f"non-loopback binds; default $DHI_CURVE_DIR or {security.default_curve_dir()}",
    )
    g.add_argument(
        "--procs",
        type=int,
        default=None,
        help="worker processes for model ops (default 1 when a model op is registered; "
        "0 runs them in the daemon's threads)",
    )
    g.add_argument(
        "--max-batch",
        type=int,
        default=None,
        help="largest batch of compatible requests (1: off); default 8 on CUDA, 1 on the CPU, "
        "where a batched forward pass saves almost nothing (docs/studio.md)",
    )
    g.add_argument(
        "--max-wait-ms",
        type=float,
        default=5.0,
        help="how long a batch may wait to fill, in milliseconds (default 5)",
    )
    g.add_argument(
        "--worker-memory-mb",
        type=int,
        default=4096,
        help="a worker above this resident memory is recycled between jobs (0: no cap)",
    )
    g.add_argument(
        "--max-jobs-total",
        type=int,
        default=None,
        help="queued + running jobs in the whole daemon before `busy` (default 64)",
    )


def serve_options(args: argparse.Namespace) -> Any:
    """StudioOptions from the parsed `dhi serve` arguments; SystemExit(2) with a clear
    message for a device or number that cannot be used."""
    from daemon.device import DeviceError, resolve
    from daemon.server import StudioOptions

    def fail(message: str) -> None:
        print(f"dhi serve: {message}", file=sys.stderr, flush=True)
        raise SystemExit(2)

    for name in ("max_batch", "max_jobs_per_client"):
        if getattr(args, name, 1) is not None and getattr(args, name, 1) < 1:
            fail(f"--{name.replace('_', '-')} must be at least 1")
    if args.procs is not None and args.procs < 0:
        fail("--procs must be 0 or more")
    if args.max_wait_ms < 0 or args.max_wait_ms > 10_000:
        fail("--max-wait-ms must be in [0, 10000]")
    try:
        dev = resolve(args.device)
    except DeviceError as exc:
        fail(str(exc))
    max_batch = args.max_batch
    if max_batch is None:  # measured: benchmarks/bench_studio.py, docs/studio.md
        max_batch = DEFAULT_GPU_BATCH if dev.startswith("cuda") else 1
    return StudioOptions(
        device=dev,
        curve_dir=args.curve_dir,
        procs=args.procs,
        max_batch=max_batch,
        max_wait_ms=args.max_wait_ms,
        worker_memory_mb=max(0, args.worker_memory_mb),
        log_level=args.log_level,
    )


# ---- dhi keys ------------------------------------------------------------------------------


def cmd_keys_new(args: argparse.Namespace) -> int:
    try:
        public, secret = security.new_keypair(args.out, args.name, force=args.force)
    except (security.KeyFileError, OSError) as exc:
        print(f"dhi keys new: {exc}", file=sys.stderr)
        return 1
    print(f"public key  {public}   (share it)")
    print(f"secret key  {secret}   (mode 0600; keep it on this machine)")
    if args.name == security.SERVER_NAME:
        (Path(args.out) / security.AUTHORISED).mkdir(exist_ok=True)
        print(
            f"authorised clients go in {Path(args.out) / security.AUTHORISED}/: "
            f"`dhi keys authorise CLIENT.key --curve-dir {args.out}`"
        )
    else:
        print(
            f"send {public} to the daemon's admin, and point this client at it with "
            f"DHI_CLIENT_KEY={secret} and DHI_SERVER_KEY=PATH/server.key"
        )
    return 0


def cmd_keys_authorise(args: argparse.Namespace) -> int:
    try:
        target = security.authorise(args.client_key, args.curve_dir)
    except (security.KeyFileError, OSError) as exc:
        print(f"dhi keys authorise: {exc}", file=sys.stderr)
        return 1
    print(f"authorised {args.client_key} as {target} (a running daemon picks it up at once)")
    return 0


def cmd_keys_show(args: argparse.Namespace) -> int:
    try:
        if str(args.key).endswith("_secret"):
            public, _ = security.load_secret(args.key)
            warning = security.permission_warning(args.key)
            if warning:
                print(f"warning: {warning}", file=sys.stderr)
        else:
            public = security.load_public(args.key)
    except security.KeyFileError as exc:
        print(f"dhi keys show: {exc}", file=sys.stderr)
        return 1
    print(public.decode())
    return 0


# ---- dhi stats -----------------------------------------------------------------------------


def cmd_stats(args: argparse.Namespace) -> int:
    from daemon.cli import query_daemon

    answer = query_daemon(args, "stats")
    if answer is None:
        return 1
    s = answer[0]
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    dev = s["device"]
    sec = s["security"]
    print(
        f"DHI daemon {s['version']} at {s['endpoint']}, up {s['uptime_s']:.0f} s, device "
        f"{dev['device']} ({dev['dtype']}{', ' + dev['gpu'] if 'gpu' in dev else ''}), "
        f"CURVE {'on' if sec['curve'] else 'off'}, {sec['rejected_handshakes']} rejected"
    )
    q = s["queues"]
    print(
        f"jobs: {s['jobs_in_flight']} in flight ({s['running']} running); queued: "
        + ", ".join(f"{name} {v['depth']}" for name, v in q.items())
        + f"; batching up to {s['batching']['max_batch']} within {s['batching']['max_wait_ms']} ms"
    )
    print(f"{'op':<14}{'jobs':>7}{'p50 ms':>9}{'p90 ms':>9}{'p99 ms':>9}  batch  outcomes")
    for name, o in s["ops"].items():
        lat = o["latency"]
        mean_batch = "" if o["mean_batch"] is None else f"{o['mean_batch']:.1f}"
        print(
            f"{name:<14}{o['jobs']:>7}{lat.get('p50_ms', 0):>9.1f}{lat.get('p90_ms', 0):>9.1f}"
            f"{lat.get('p99_ms', 0):>9.1f}  {mean_batch:>5}  "
            + ", ".join(f"{k} {v}" for k, v in o["outcomes"].items())
        )
    if s["busy"]:
        print("busy replies: " + ", ".join(f"{k} {v}" for k, v in s["busy"].items()))
    for w in s["workers"]:
        print(
            f"worker {w['index']}: pid {w['pid']}, {'up' if w['alive'] else 'DOWN'}, "
            f"{w['jobs']} jobs, {w['restarts']} restarts, {w['recycled']} recycled, "
            f"rss {w['rss_mb']} MB (cap {w['memory_cap_mb']})"
        )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from daemon.cli import add_client_args

    keys = sub.add_parser("keys", help="CURVE keys for studio mode (docs/studio.md)")
    ksub = keys.add_subparsers(dest="keys_command", metavar="ACTION")
    ksub.required = True
    p = ksub.add_parser("new", help="write a key pair: NAME.key (public), NAME.key_secret")
    p.add_argument("--out", type=Path, required=True, help="folder to write the pair into")
    p.add_argument("--name", default=security.SERVER_NAME, help='file name stem (default "server")')
    p.add_argument("--force", action="store_true", help="replace an existing pair")
    p.set_defaults(func=cmd_keys_new)
    p = ksub.add_parser("authorise", help="let a client in: copy its public key to the folder")
    p.add_argument("client_key", type=Path, metavar="CLIENT.key")
    p.add_argument(
        "--curve-dir",
        type=Path,
        default=security.default_curve_dir(),
        help=f"the daemon's key folder (default $DHI_CURVE_DIR or {security.default_curve_dir()})",
    )
    p.set_defaults(func=cmd_keys_authorise)
    p = ksub.add_parser("show", help="print the public key of a key file (checks it)")
    p.add_argument("key", type=Path)
    p.set_defaults(func=cmd_keys_show)

    p = sub.add_parser("stats", help="queue depths, latencies, batches, workers and device")
    add_client_args(p)
    p.add_argument("--json", action="store_true", help="print the raw JSON")
    p.set_defaults(func=cmd_stats)
