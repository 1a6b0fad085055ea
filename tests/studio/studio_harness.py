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


def isolate_client_config(monkeypatch, tmp: Path) -> None:  # noqa: ANN001 - pytest's fixture
    """Clients under test must not pick up keys from the machine's own config."""
    monkeypatch.setenv("DHI_CLIENT_CONFIG", str(tmp / "no-such-client.toml"))
    monkeypatch.delenv("DHI_SERVER_KEY", raising=False)
    monkeypatch.delenv("DHI_CLIENT_KEY", raising=False)


def start_curve_daemon(tmp: Path):  # noqa: ANN201 - a daemon_harness.DaemonProcess
    """A real daemon with CURVE on, its keys in ``tmp`` (``.keys``), no worker processes."""
    from daemon_harness import start_daemon

    keys = make_keys(tmp)
    d = start_daemon(tmp, "--curve-dir", str(keys.curve_dir), "--procs", "0")
    d.keys = keys
    d.tmp = tmp
    return d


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


def concurrent_calls(
    endpoint: str,
    op: str,
    jobs: dict,
    timeout: float,
    keep,  # noqa: ANN001 - Reply -> what the test compares
) -> dict:
    """Send every job {key: (args, image)} from its own client at the same moment (a
    barrier), as many artists pressing the button at once; {key: keep(reply) or DHIError}."""
    import threading

    from daemon.client import Client, DHIError

    got: dict = {}
    lock = threading.Lock()
    go = threading.Barrier(len(jobs))

    def artist(k) -> None:  # noqa: ANN001
        args, img = jobs[k]
        with Client(endpoint, timeout=timeout) as c:
            c.ensure_connected()
            go.wait(30)
            try:
                out: object = keep(c.call(op, args, [("image", img)]))
            except DHIError as exc:
                out = exc
            with lock:
                got[k] = out

    threads = [threading.Thread(target=artist, args=(k,)) for k in jobs]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout + 60)
    return got
