"""Run a Python batch script inside real, headless GIMP 3 with the DHI plug-in installed.

Used by the slow GIMP test, the round-trip benchmark and the docs screenshots. It finds
GIMP 3 either on this machine (Debian 13+: `gimp-console-3.0` on PATH) or in the trixie
chroot that `scripts/setup-gimp.sh` builds on Debian 12, and runs

    gimp-console-3.0 -i -n -f --batch-interpreter=python-fu-eval -b - --quit

with a throwaway GIMP3_DIRECTORY holding only our plug-in. In the chroot, /proc and
/dev are mounted inside a private mount namespace (`unshare --mount`), so nothing is
left mounted afterwards; the network namespace is shared, so the plug-in reaches a
daemon listening on 127.0.0.1 outside the chroot.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_CHROOT = Path(os.environ.get("DHI_GIMP_CHROOT", "/var/cache/dhi/trixie-gimp"))
STAMP = ".dhi-gimp-ready"
GIMP_ARGS = ["-i", "-n", "-f", "--batch-interpreter=python-fu-eval", "-b", "-", "--quit"]
RESULT_RE = re.compile(r"^(?:\w+: )?(\d+) passed, (\d+) failed", re.M)


@dataclass
class GimpInstall:
    """Where GIMP 3 is: `root` is None for the host, else the chroot folder."""

    root: Path | None
    exe: str = "gimp-console-3.0"

    def describe(self) -> str:
        return f"chroot {self.root}" if self.root else "this machine"

    def host_path(self, inner: str) -> Path:
        """A path as GIMP sees it -> the same file on the host."""
        return Path(inner) if self.root is None else self.root / inner.lstrip("/")


def find_gimp() -> tuple[GimpInstall | None, str]:
    """(install, "") or (None, why not and what to run)."""
    exe = shutil.which("gimp-console-3.0")
    if exe:
        probe = subprocess.run(
            ["python3", "-c", "import gi; gi.require_version('Gimp', '3.0')"],
            capture_output=True,
            timeout=60,
        )
        if probe.returncode == 0:
            return GimpInstall(None, exe), ""
    root = DEFAULT_CHROOT
    if (root / STAMP).is_file() and (root / "usr/bin/gimp-console-3.0").exists():
        if os.geteuid() != 0:
            return None, f"the GIMP chroot {root} needs root to enter (chroot, unshare)"
        if not shutil.which("unshare"):
            return None, "unshare (util-linux) is missing"
        return GimpInstall(root), ""
    return None, (
        "GIMP 3 is not installed: run `bash scripts/setup-gimp.sh` (Debian 13: apt; "
        f"Debian 12: builds a trixie chroot at {root})"
    )


@dataclass
class BatchRun:
    returncode: int
    output: str
    passed: int | None = None
    failed: int | None = None
    workdir: Path | None = None
    inner_workdir: str = ""
    files: dict[str, Path] = field(default_factory=dict)

    def tail(self, n: int = 60) -> str:
        return "\n".join(self.output.splitlines()[-n:])


class GimpSession:
    """A throwaway GIMP profile with the plug-in installed, and a scratch folder GIMP sees."""

    def __init__(self, gimp: GimpInstall, endpoint: str, transport: str = "auto") -> None:
        from daemon.gimp_install import install

        self.gimp = gimp
        base = gimp.host_path("/tmp")
        base.mkdir(parents=True, exist_ok=True)
        self.workdir = Path(tempfile.mkdtemp(prefix="dhi-gimp-", dir=base))
        self.workdir.chmod(0o755)
        self.inner = "/tmp/" + self.workdir.name if gimp.root else str(self.workdir)
        profile = self.workdir / "profile"
        profile.mkdir()
        # A fresh profile: no update checks or welcome dialog, nothing from the user's GIMP.
        (profile / "gimprc").write_text("(check-updates no)\n(show-welcome-dialog no)\n")
        install(profile, endpoint)
        self.endpoint = endpoint
        self.transport = transport

    def put(self, name: str, data: bytes) -> str:
        """Write a file GIMP can read; returns its path as GIMP sees it."""
        (self.workdir / name).write_bytes(data)
        return f"{self.inner}/{name}"

    def host(self, inner_name: str) -> Path:
        return self.workdir / inner_name

    def run(
        self, script: str, timeout: float = 240.0, env: dict[str, str] | None = None
    ) -> BatchRun:
        inner_env = {
            "HOME": self.inner,
            "GIMP3_DIRECTORY": f"{self.inner}/profile",
            "XDG_CACHE_HOME": f"{self.inner}/cache",
            "XDG_CONFIG_HOME": f"{self.inner}/config",
            "PATH": "/usr/local/bin:/usr/bin:/bin",
            "LANG": "C.UTF-8",
            "DHI_ENDPOINT": self.endpoint,
            "DHI_TRANSPORT": self.transport,
            "DHI_WORK": self.inner,
            "PYTHONUNBUFFERED": "1",
            "NO_AT_BRIDGE": "1",
            **(env or {}),
        }
        env_args = [f"{k}={v}" for k, v in inner_env.items()]
        gimp = self.gimp
        if gimp.root is None:
            cmd = ["env", "-i", *env_args, gimp.exe, *GIMP_ARGS]
        else:
            inner = " ".join(["exec chroot", '"$0"', "/usr/bin/env -i", '"$@"'])
            cmd = [
                "unshare", "--mount", "--propagation", "private", "/bin/sh", "-ec",
                'mount -t proc proc "$0/proc"; mount --rbind /dev "$0/dev"; ' + inner,
                str(gimp.root), *env_args, "/usr/bin/gimp-console-3.0", *GIMP_ARGS,
            ]  # fmt: skip
        try:
            proc = subprocess.run(
                cmd,
                input=script,
                capture_output=True,
                text=True,
                timeout=timeout,
                errors="replace",
            )
            rc, out = proc.returncode, proc.stdout + proc.stderr
        except subprocess.TimeoutExpired as exc:
            out = (exc.stdout or "") + (exc.stderr or "")
            out = out if isinstance(out, str) else out.decode(errors="replace")
            rc, out = 124, out + f"\n[GIMP did not finish within {timeout:g} s]"
        run = BatchRun(rc, out, workdir=self.workdir, inner_workdir=self.inner)
        found = RESULT_RE.findall(out)
        if found:
            run.passed, run.failed = int(found[-1][0]), int(found[-1][1])
        return run

    def close(self) -> None:
        shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> GimpSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
