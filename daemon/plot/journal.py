"""The plot job journal: which program line the machine acknowledged last, per port.

It is an append-only text file: a JSON header (program hash, line count, input, profile), then
one line per acknowledged program line, then a JSON footer when the job ends.  Appending a few
bytes per ``ok`` costs little and survives the sender being killed at any point, so
``dhi plot --resume`` continues at the exact line after the last acknowledged one.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO


def state_dir() -> Path:
    env = os.environ.get("DHI_STATE_DIR")
    base = Path(env) if env else Path.home() / ".local" / "state" / "dhi"
    return base / "plot"


def journal_path(port: str) -> Path:
    key = re.sub(r"[^A-Za-z0-9_.-]+", "_", port).strip("_") or "port"
    base = state_dir()
    if port.startswith("fakegrbl:") and "DHI_STATE_DIR" not in os.environ:
        # An emulator's plots cannot be resumed on real paper: keep them out of ~/.local.
        base = Path(tempfile.gettempdir()) / "dhi-fakegrbl" / "plot"
    return base / f"{key[:100]}.journal"


@dataclass
class JournalState:
    meta: dict[str, Any]
    acked: int  # program lines acknowledged: the next line to send has this index
    status: str  # "running" (interrupted), "done", "stopped", "failed"
    footer: dict[str, Any] = field(default_factory=dict)


class Journal:
    def __init__(self, path: Path) -> None:
        self.path = path
        self._f: TextIO | None = None

    def begin(self, meta: dict[str, Any], acked: int = 0) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "w", encoding="utf-8")  # noqa: SIM115 - held for the job
        header = dict(meta, started=time.time(), resumed_at=acked)
        self._f.write(json.dumps(header) + "\n")
        if acked:
            self._f.write(f"{acked}\n")
        self._f.flush()

    def ack(self, acked: int) -> None:
        if self._f is not None:
            self._f.write(f"{acked}\n")
            self._f.flush()  # to the OS: a killed sender loses nothing

    def end(self, status: str, **info: Any) -> None:
        if self._f is None:
            return
        self._f.write(json.dumps({"status": status, "ended": time.time(), **info}) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        self._f = None

    @staticmethod
    def load(path: Path) -> JournalState | None:
        try:
            text = path.read_text(encoding="utf-8")
        except OSError:
            return None
        lines = text.splitlines()
        if not lines:
            return None
        try:
            meta = json.loads(lines[0])
        except json.JSONDecodeError:
            return None
        acked, status, footer = 0, "running", {}
        for ln in lines[1:]:
            if ln.startswith("{"):
                try:
                    footer = json.loads(ln)
                    status = footer.get("status", status)
                except json.JSONDecodeError:
                    pass  # a torn last write
            elif ln.strip().isdigit():
                acked = int(ln)
        return JournalState(meta, acked, status, footer)
