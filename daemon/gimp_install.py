"""`dhi install-gimp-plugin` / `dhi uninstall-gimp-plugin`: put the GIMP 3 plug-in in place.

GIMP 3 loads a Python plug-in only from its own folder named like the file
(`plug-ins/dhi/dhi.py`) with the run bit set; a loose file is skipped silently. The
user folder is `$GIMP3_DIRECTORY`, else per platform:

- Linux: `$XDG_CONFIG_HOME/GIMP/3.x` (Flatpak: `~/.var/app/org.gimp.GIMP/config/GIMP/3.x`)
- Windows: `%APPDATA%\\GIMP\\3.x`
- macOS: `~/Library/Application Support/GIMP/3.x`

where 3.x is GIMP's own version (3.0, 3.2, ...). Next to the plug-in we write
`dhi-config.json`: the daemon endpoint and this install's `dhi` command, so the
plug-in can name the exact command, or offer to start the daemon.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

from daemon import __version__

PLUGIN_SRC = Path(__file__).resolve().parent.parent / "gimp_plugin" / "dhi"
PLUGIN_FILES = ("dhi.py", "dhi_client.py", "zmtp.py", "pixels.py")
ENTRY = "dhi.py"
CONFIG_NAME = "dhi-config.json"
GIMP_VERSIONS = ("3.2", "3.0")  # newest first; libgimp's API stays "3.0" in both


class InstallError(Exception):
    """Something the user can fix; the message says what."""


def gimp_base_dirs() -> list[Path]:
    """Folders that hold GIMP's versioned user folders, most likely first."""
    home = Path.home()
    if sys.platform == "win32":
        appdata = os.environ.get("APPDATA")
        return [Path(appdata) / "GIMP"] if appdata else [home / "AppData" / "Roaming" / "GIMP"]
    if sys.platform == "darwin":
        return [home / "Library" / "Application Support" / "GIMP"]
    xdg = os.environ.get("XDG_CONFIG_HOME")
    return [
        (Path(xdg) if xdg else home / ".config") / "GIMP",
        home / ".var" / "app" / "org.gimp.GIMP" / "config" / "GIMP",  # Flatpak
    ]


def candidate_user_dirs() -> list[Path]:
    """Existing GIMP 3 user folders ($GIMP3_DIRECTORY first), newest version first."""
    env = os.environ.get("GIMP3_DIRECTORY")
    found: list[Path] = [Path(env)] if env else []
    for base in gimp_base_dirs():
        for version in GIMP_VERSIONS:
            d = base / version
            if d.is_dir() and d not in found:
                found.append(d)
    return found


def default_user_dir() -> Path:
    """Where to install when no --gimp-dir is given."""
    found = candidate_user_dirs()
    if found:
        return found[0]
    # GIMP 3 not started yet: its folder appears on first start; 3.0 is the common one.
    return gimp_base_dirs()[0] / "3.0"


def plugin_dir_for(gimp_dir: Path) -> Path:
    """`--gimp-dir` may name the user folder or its plug-ins folder."""
    if gimp_dir.name == "plug-ins":
        return gimp_dir / "dhi"
    if gimp_dir.name == "dhi" and gimp_dir.parent.name == "plug-ins":
        return gimp_dir
    return gimp_dir / "plug-ins" / "dhi"


def dhi_executable() -> str:
    """This install's `dhi` command (the venv's script next to the running Python)."""
    exe_name = "dhi.exe" if sys.platform == "win32" else "dhi"
    scripts = "Scripts" if sys.platform == "win32" else "bin"
    beside = Path(sys.executable).parent / exe_name
    if beside.is_file():
        return str(beside)
    venv_bin = Path(sys.prefix) / scripts / exe_name
    if venv_bin.is_file():
        return str(venv_bin)
    return shutil.which("dhi") or ""


def _is_ours(folder: Path) -> bool:
    return (
        (folder / CONFIG_NAME).is_file()
        or (folder / ENTRY).is_file()
        and ("DhiPlugIn" in (folder / ENTRY).read_text(errors="replace"))
    )


def install(gimp_dir: Path | None, endpoint: str, explicit: bool = False) -> Path:
    """Copy the plug-in into `gimp_dir` (or the default) and write its config."""
    missing = [f for f in PLUGIN_FILES if not (PLUGIN_SRC / f).is_file()]
    if missing:
        raise InstallError(
            f"the plug-in's files {missing} are missing from {PLUGIN_SRC}; "
            "reinstall DHI from a complete checkout"
        )
    if gimp_dir is None:
        gimp_dir = default_user_dir()
    elif not gimp_dir.exists():
        raise InstallError(
            f"{gimp_dir} does not exist. Give GIMP's user folder (GIMP shows it in "
            "Edit ▸ Preferences ▸ Folders), e.g. ~/.config/GIMP/3.0, or leave out --gimp-dir"
        )
    elif not gimp_dir.is_dir():
        raise InstallError(f"{gimp_dir} is a file; --gimp-dir must be GIMP's user folder")
    target = plugin_dir_for(gimp_dir)
    if target.exists() and any(target.iterdir()) and not _is_ours(target):
        raise InstallError(
            f"{target} already exists and is not a DHI plug-in; move it away and run this again"
        )
    try:
        target.mkdir(parents=True, exist_ok=True)
        for name in PLUGIN_FILES:
            dest = target / name
            shutil.copyfile(PLUGIN_SRC / name, dest)
            dest.chmod(0o755 if name == ENTRY else 0o644)  # GIMP runs only executable files
        config = {
            "endpoint": endpoint,
            "install_dir": str(PLUGIN_SRC.parent.parent),
            "dhi_executable": dhi_executable(),
            "python": sys.executable,
            "version": __version__,
            "installed_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        (target / CONFIG_NAME).write_text(json.dumps(config, indent=2) + "\n", encoding="utf-8")
    except PermissionError as exc:
        raise InstallError(f"cannot write {exc.filename}: permission denied") from None
    except OSError as exc:
        raise InstallError(f"cannot install into {target}: {exc.strerror or exc}") from None
    return target


def uninstall(gimp_dir: Path | None) -> list[Path]:
    """Remove the plug-in from `gimp_dir`, or from every GIMP 3 user folder found."""
    dirs = [gimp_dir] if gimp_dir is not None else candidate_user_dirs()
    removed: list[Path] = []
    for d in dirs:
        target = plugin_dir_for(d)
        if not target.is_dir():
            continue
        if not _is_ours(target):
            raise InstallError(f"{target} is not a DHI plug-in; left it alone")
        shutil.rmtree(target)
        removed.append(target)
    return removed


# ---- CLI ----------------------------------------------------------------------------------


def cmd_install(args: argparse.Namespace) -> int:
    from daemon.server import default_endpoint

    endpoint = args.endpoint or default_endpoint()
    try:
        target = install(args.gimp_dir, endpoint)
    except InstallError as exc:
        print(f"dhi install-gimp-plugin: {exc}", file=sys.stderr)
        return 1
    print(f"installed the DHI plug-in in {target}")
    print(f"  daemon endpoint: {endpoint} (start it with `dhi serve --bind {endpoint}`)")
    print("  restart GIMP, then find it under Filters ▸ DHI")
    return 0


def cmd_uninstall(args: argparse.Namespace) -> int:
    try:
        removed = uninstall(args.gimp_dir)
    except InstallError as exc:
        print(f"dhi uninstall-gimp-plugin: {exc}", file=sys.stderr)
        return 1
    if not removed:
        where = args.gimp_dir or ", ".join(map(str, candidate_user_dirs())) or "any GIMP 3 folder"
        print(f"no DHI plug-in found in {where}; nothing to remove")
        return 0
    for path in removed:
        print(f"removed {path}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "install-gimp-plugin",
        help="install the GIMP 3 plug-in (Filters ▸ DHI) into GIMP's user folder",
    )
    p.add_argument(
        "--gimp-dir",
        type=Path,
        default=None,
        help="GIMP's user folder (default: $GIMP3_DIRECTORY or the newest GIMP 3.x folder)",
    )
    p.add_argument(
        "--endpoint",
        default=None,
        help="daemon endpoint the plug-in uses (default $DHI_ENDPOINT or tcp://127.0.0.1:5555)",
    )
    p.set_defaults(func=cmd_install)
    p = sub.add_parser("uninstall-gimp-plugin", help="remove the GIMP plug-in")
    p.add_argument("--gimp-dir", type=Path, default=None, help="GIMP's user folder")
    p.set_defaults(func=cmd_uninstall)
