"""Start and stop the real daemon in a subprocess (imported by conftest.py and by tests)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class DaemonProcess:
    def __init__(self, endpoint: str, proc: subprocess.Popen, log_path: Path) -> None:
        self.endpoint = endpoint
        self.proc = proc
        self.log_path = log_path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None


def start_daemon(
    tmp: Path,
    *extra: str,
    endpoint: str | None = None,
    env: dict[str, str] | None = None,
    wait: float = 60.0,
) -> DaemonProcess:
    """Start `dhi serve` and wait for its "listening" line."""
    endpoint = endpoint or f"tcp://127.0.0.1:{free_port()}"
    log_path = tmp / f"daemon-{time.monotonic_ns()}.log"
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
    proc = subprocess.Popen(
        [sys.executable, "-m", "daemon.cli", "serve", "--bind", endpoint, *extra],
        stdout=subprocess.PIPE,
        stderr=open(log_path, "w"),  # noqa: SIM115 - the child owns it
        text=True,
        env=full_env,
        cwd=ROOT,
    )
    deadline = time.monotonic() + wait
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if "listening on" in line:
            return DaemonProcess(line.rsplit(" ", 1)[-1].strip(), proc, log_path)
        if proc.poll() is not None:
            break
    proc.kill()
    raise RuntimeError(f"daemon did not start: {log_path.read_text()}")


def stop_daemon(d: DaemonProcess) -> int:
    if d.proc.poll() is None:
        d.proc.terminate()
        try:
            d.proc.wait(15)
        except subprocess.TimeoutExpired:
            d.proc.kill()
            d.proc.wait()
    return d.proc.returncode
