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

    def command(self, env: dict[str, str] | None = None, display: str = "") -> list[str]:
        """The command line: gimp-console (headless), or the GUI on X `display` (":99")."""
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
            **({"DISPLAY": display} if display else {}),
            **(env or {}),
        }
        env_args = [f"{k}={v}" for k, v in inner_env.items()]
        exe, args = "gimp-console-3.0", GIMP_ARGS
        if display:  # the GUI, for dialog screenshots; the script keeps it open
            exe, args = (
                "gimp-3.0",
                ["-n", "-f", "-s", "--batch-interpreter=python-fu-eval", "-b", "-"],
            )
        gimp = self.gimp
        if gimp.root is None:
            return ["env", "-i", *env_args, shutil.which(exe) or exe, *args]
        x11 = (
            'mkdir -p "$0/tmp/.X11-unix"; mount --bind /tmp/.X11-unix "$0/tmp/.X11-unix"; '
            if display
            else ""
        )
        return [
            "unshare", "--mount", "--propagation", "private", "/bin/sh", "-ec",
            'mount -t proc proc "$0/proc"; mount --rbind /dev "$0/dev"; ' + x11
            + 'exec chroot "$0" /usr/bin/env -i "$@"',
            str(gimp.root), *env_args, f"/usr/bin/{exe}", *args,
        ]  # fmt: skip

    def run(
        self, script: str, timeout: float = 240.0, env: dict[str, str] | None = None
    ) -> BatchRun:
        """Run a batch script headless and wait (bounded) for GIMP to quit."""
        try:
            proc = subprocess.run(
                self.command(env),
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

    def spawn(self, script: str, display: str, env: dict[str, str] | None = None, log=None):
        """Start the GUI with a batch script and return at once (its own process group)."""
        proc = subprocess.Popen(
            self.command(env, display),
            stdin=subprocess.PIPE,
            stdout=log or subprocess.DEVNULL,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        assert proc.stdin is not None
        proc.stdin.write(script)
        proc.stdin.close()
        return proc

    def close(self) -> None:
        shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> GimpSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def sample_drawing(size: int = 320) -> bytes:
    """A PNG contour drawing (a box and a cylinder) for smoke runs, `size` pixels wide.

    A bundled sample (samples/*.png) is preferred where one exists; this one needs
    nothing but Pillow, so the GIMP test and the benchmark always have a drawing.
    """
    import io

    from PIL import Image, ImageDraw

    s = size / 320
    im = Image.new("L", (size, round(240 * s)), 255)
    d = ImageDraw.Draw(im)
    width = max(2, round(3 * s))

    def pts(*xy: tuple[float, float]) -> list[tuple[float, float]]:
        return [(x * s, y * s) for x, y in xy]

    d.polygon(pts((60, 90), (150, 60), (230, 90), (140, 125)), outline=0, width=width)
    d.line(pts((60, 90), (60, 190), (140, 220), (230, 190), (230, 90)), fill=0, width=width)
    d.line(pts((140, 125), (140, 220)), fill=0, width=width)
    d.ellipse(pts((245, 40), (300, 70)), outline=0, width=width)
    d.line(pts((245, 55), (245, 150)), fill=0, width=width)
    d.line(pts((300, 55), (300, 150)), fill=0, width=width)
    d.arc(pts((245, 135), (300, 165)), 0, 180, fill=0, width=width)
    buf = io.BytesIO()
    im.save(buf, "PNG")
    return buf.getvalue()


def bundled_or_sample_drawing() -> bytes:
    """The bundled contour sample (samples/contours/cube.png), else a drawn one."""
    root = Path(__file__).resolve().parent.parent
    preferred = root / "samples" / "contours" / "cube.png"
    if preferred.is_file():
        return preferred.read_bytes()
    for p in sorted((root / "samples").glob("**/*.png")):
        return p.read_bytes()
    return sample_drawing()
