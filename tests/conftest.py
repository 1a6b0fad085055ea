"""Shared fixtures: the real daemon in a subprocess, on loopback or ipc."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from daemon_harness import DaemonProcess, free_port, start_daemon, stop_daemon

__all__ = ["DaemonProcess", "free_port", "start_daemon", "stop_daemon"]

# The models' CPU backend follows the CPU (daemon/onnx_cache.py `backend_wanted`: bf16 where it
# is native, else ONNX Runtime). The suite pins ONNX Runtime in fp32, for this process and the
# daemons it starts, so that its expectations hold on every machine; the bf16 path has tests
# of its own (tests/daemon/test_daemon_cpu_backend.py). Export DHI_*_BACKEND to override.
os.environ.setdefault("DHI_SEG_BACKEND", "onnx")
os.environ.setdefault("DHI_HATCH_BACKEND", "onnx")


@pytest.fixture(scope="session")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DaemonProcess]:
    """One real daemon for the whole session (tests must not kill it)."""
    d = start_daemon(tmp_path_factory.mktemp("daemon"), "--workers", "2")
    yield d
    stop_daemon(d)


@pytest.fixture
def fresh_daemon(tmp_path: Path) -> Iterator[DaemonProcess]:
    """A daemon of the test's own, for tests that disturb it."""
    d = start_daemon(tmp_path, "--workers", "2")
    yield d
    stop_daemon(d)
