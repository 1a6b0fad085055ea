"""Shared fixtures: the real daemon in a subprocess, on loopback or ipc."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from daemon_harness import DaemonProcess, free_port, start_daemon, stop_daemon

__all__ = ["DaemonProcess", "free_port", "start_daemon", "stop_daemon"]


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
