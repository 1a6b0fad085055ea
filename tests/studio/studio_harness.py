"""Helpers for the studio-mode tests: key folders and daemons that must refuse to start."""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from daemon import security

ROOT = Path(__file__).resolve().parents[2]


@dataclass
class Keys:
    curve_dir: Path  # the daemon's folder: server.key_secret + authorised_clients/
    server_public: Path  # server.key, as handed to clients
    client_public: Path
    client_secret: Path


def make_keys(tmp: Path, client: str = "alice", authorise: bool = True) -> Keys:
    curve_dir = tmp / "curve"
    server_pub, _ = security.new_keypair(curve_dir, "server")
    (curve_dir / security.AUTHORISED).mkdir(exist_ok=True)
    client_pub, client_sec = security.new_keypair(tmp / "clients", client)
    if authorise:
        security.authorise(client_pub, curve_dir)
    return Keys(curve_dir, server_pub, client_pub, client_sec)


def run_serve(
    *args: str, env: dict[str, str] | None = None, timeout: float = 90
) -> tuple[int, str]:
    """`dhi serve ...` expected to exit on its own: (exit code, stdout + stderr)."""
    proc = subprocess.run(
        [sys.executable, "-m", "daemon.cli", "serve", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        env={**os.environ, **(env or {})},
    )
    return proc.returncode, proc.stdout + proc.stderr


def run_dhi(*args: str) -> tuple[int, str]:
    """`dhi ...` in this process (no interpreter start-up): (exit code, stdout + stderr)."""
    from daemon.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        try:
            code = main(list(args))
        except SystemExit as exc:  # argparse errors
            code = int(exc.code or 0)
    return code, out.getvalue()


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")
