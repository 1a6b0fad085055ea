"""Finding Debian's Blender and checking that it is one the scripts support."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

# The scripts use the 3.x Python API (Mesh.use_auto_smooth, removed in 4.1); 3.4 is Debian 12's.
MIN_VERSION = (3, 4)
MAX_VERSION_EXCLUSIVE = (4, 1)
SCRIPTS = Path(__file__).resolve().parents[2] / "blender_scripts"


class BlenderError(RuntimeError):
    """Blender is missing, broken or of an unsupported version; the message says what to do."""


@dataclass(frozen=True)
class Blender:
    path: str
    version: tuple[int, int, int]

    def command(self, script: str, *args: str) -> list[str]:
        return [
            self.path,
            "-b",
            "--factory-startup",
            "-noaudio",
            "-P",
            str(SCRIPTS / script),
            "--",
            *args,
        ]


def find_blender(explicit: str | None = None) -> Blender:
    """The Blender to use: `explicit`, else $DHI_BLENDER, else `blender` on PATH."""
    name = explicit or os.environ.get("DHI_BLENDER") or "blender"
    path = shutil.which(name)
    if path is None:
        raise BlenderError(
            f"Blender not found ({name!r} is not on PATH). Install it with "
            "`sudo apt-get install --no-install-recommends blender` (Debian 12 ships 3.4) "
            "or pass --blender /path/to/blender"
        )
    try:
        proc = subprocess.run(
            [path, "-b", "--factory-startup", "--version"],
            capture_output=True,
            text=True,
            timeout=60,
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise BlenderError(f"could not run {path} --version: {exc}") from None
    m = re.search(r"Blender (\d+)\.(\d+)(?:\.(\d+))?", proc.stdout + proc.stderr)
    if m is None:
        raise BlenderError(f"{path} did not report a Blender version; is it really Blender?")
    version = (int(m.group(1)), int(m.group(2)), int(m.group(3) or 0))
    shown = ".".join(map(str, version))
    if version[:2] < MIN_VERSION:
        raise BlenderError(
            f"Blender {shown} at {path} is too old: SHAD3S needs {'.'.join(map(str, MIN_VERSION))} "
            "or newer (Freestyle as a render pass, the exact boolean solver); install Debian 12's blender"
        )
    if version[:2] >= MAX_VERSION_EXCLUSIVE:
        raise BlenderError(
            f"Blender {shown} at {path} is too new: the scripts use the 3.x API (auto smooth was "
            f"removed in 4.1); use a Blender 3.4 .. 4.0, e.g. Debian 12's"
        )
    return Blender(path, version)
