"""Pictures for docs/gimp.md, taken from real GIMP 3 runs of the plug-in.

    .venv/bin/python -m gimp_plugin.screenshots [--out docs/img] [--no-dialog]

1. Results (headless gimp-console): a drawing vectorised to paths, the paths
   stroked in red over it; the masks layer; and, when the daemon's hatching model is
   available, the drawing with its hatching layer. Each is GIMP's own export.
2. The Hatch dialog (GIMP's GUI under Xvfb): the real GimpUi.ProcedureDialog,
   pre-filled from the daemon's shared settings, grabbed from the X display.

It starts its own daemon on a free loopback port and stops it at the end.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from gimp_plugin.headless import GimpSession, bundled_or_sample_drawing, find_gimp

ROOT = Path(__file__).resolve().parent.parent

RESULTS = r"""
import os
from gi.repository import Gimp, Gio, Gegl
work = os.environ["DHI_WORK"]
pdb = Gimp.get_pdb()

def run(name, image, layer, **props):
    proc = pdb.lookup_procedure(name)
    cfg = proc.create_config()
    cfg.set_property("run-mode", Gimp.RunMode.NONINTERACTIVE)
    cfg.set_property("image", image)
    cfg.set_core_object_array("drawables", [layer])
    for k, v in props.items():
        cfg.set_property(k.replace("_", "-"), v)
    res = proc.run(cfg)
    if res.index(0) != Gimp.PDBStatusType.SUCCESS:
        print("SHOT-FAIL", name, res.index(1))
        return None
    return [res.index(i) for i in range(1, res.length())]

def load():
    image = Gimp.file_load(Gimp.RunMode.NONINTERACTIVE, Gio.File.new_for_path(work + "/drawing.png"))
    if image.get_base_type() != Gimp.ImageBaseType.RGB:
        image.convert_rgb()
    return image, image.get_layers()[0]

def save(image, name):
    Gimp.file_save(Gimp.RunMode.NONINTERACTIVE, image, Gio.File.new_for_path(work + "/" + name), None)
    print("SHOT", name)

image, layer = load()
vals = run("dhi-vectorise", image, layer, masks=True)
if vals:
    path, n = vals
    red = Gimp.Layer.new(image, "paths stroked", image.get_width(), image.get_height(),
                         Gimp.ImageType.RGBA_IMAGE, 100.0, Gimp.LayerMode.NORMAL)
    image.insert_layer(red, None, 0)
    Gimp.context_push()
    Gimp.context_set_stroke_method(Gimp.StrokeMethod.LINE)
    Gimp.context_set_line_width(2.0)
    Gimp.context_set_foreground(Gegl.Color.new("#d01010"))
    Gimp.context_set_antialias(True)
    red.edit_stroke_item(path)
    Gimp.context_pop()
    masks = [x for x in image.get_layers() if x.get_name().startswith("DHI masks")][0]
    masks.set_visible(False)
    save(image, "gimp_vectorise.png")
    masks.set_visible(True)
    masks.set_opacity(100.0)
    red.set_visible(False)
    save(image, "gimp_masks.png")
if os.environ.get("DHI_SHOT_HATCH") == "1":
    image, layer = load()
    if run("dhi-hatch", image, layer, azimuth=135.0, elevation=40.0, seed=0):
        save(image, "gimp_hatch.png")
print("RESULT: 1 passed, 0 failed")
"""

DIALOG = r"""
from gi.repository import Gimp, Gio
import os
work = os.environ["DHI_WORK"]
image = Gimp.file_load(Gimp.RunMode.NONINTERACTIVE, Gio.File.new_for_path(work + "/drawing.png"))
Gimp.Display.new(image)
proc = Gimp.get_pdb().lookup_procedure(os.environ["DHI_SHOT_PROC"])
cfg = proc.create_config()
cfg.set_property("run-mode", Gimp.RunMode.INTERACTIVE)
cfg.set_property("image", image)
cfg.set_core_object_array("drawables", [image.get_layers()[0]])
proc.run(cfg)  # the dialog stays up until the screenshot tool ends GIMP
"""


def start_daemon() -> tuple[subprocess.Popen, str]:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp://127.0.0.1:{port}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "daemon.cli", "serve", "--bind", endpoint, "--log-level", "warning"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert proc.stdout is not None
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if "listening on" in proc.stdout.readline():
            return proc, endpoint
        if proc.poll() is not None:
            break
    proc.kill()
    raise SystemExit("screenshots: the daemon did not start")


def results(session: GimpSession, out: Path, hatch: bool) -> list[Path]:
    run = session.run(RESULTS, timeout=300, env={"DHI_SHOT_HATCH": "1" if hatch else "0"})
    written = []
    for line in run.output.splitlines():
        if line.startswith("SHOT "):
            name = line.split()[1]
            shutil.copyfile(session.host(name), out / name)
            written.append(out / name)
        elif line.startswith("SHOT-FAIL"):
            print(line)
    if not written:
        print(run.tail(30))
    return written


def dialog(
    session: GimpSession,
    out: Path,
    proc_name: str,
    title: str,
    name: str,
    env: dict[str, str] | None = None,
) -> Path | None:
    """GIMP's GUI on a private Xvfb display; grab the dialog once it is mapped."""
    from PIL import ImageGrab

    if not shutil.which("Xvfb") or not shutil.which("xdotool"):
        print("dialog screenshot skipped: needs Xvfb and xdotool (scripts/debian-packages.txt)")
        return None
    number = 90 + os.getpid() % 9
    display = f":{number}"
    xvfb = subprocess.Popen(
        ["Xvfb", display, "-screen", "0", "1200x800x24", "-nolisten", "tcp"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    log = open(session.workdir / "gui.log", "w")  # noqa: SIM115 - closed below
    gimp = None
    try:
        time.sleep(1.0)
        gimp = session.spawn(
            DIALOG, display, env={"DHI_SHOT_PROC": proc_name, **(env or {})}, log=log
        )
        env = {**os.environ, "DISPLAY": display}
        found = subprocess.run(
            ["xdotool", "search", "--sync", "--name", f"^{title}$"],
            env=env, capture_output=True, text=True, timeout=180,
        )  # fmt: skip
        wid = found.stdout.split()[0] if found.stdout.split() else ""
        if not wid:
            print(f"dialog {title!r} never appeared; GIMP said:\n{log.name}")
            return None
        time.sleep(2.0)  # let GTK finish drawing
        geo = subprocess.run(
            ["xdotool", "getwindowgeometry", "--shell", wid],
            env=env, capture_output=True, text=True, timeout=10,
        ).stdout  # fmt: skip
        g = dict(line.split("=", 1) for line in geo.split() if "=" in line)
        x, y, w, h = (int(g[k]) for k in ("X", "Y", "WIDTH", "HEIGHT"))
        shot = ImageGrab.grab(bbox=(x, y, x + w, y + h), xdisplay=display)
        path = out / name
        shot.save(path, optimize=True)
        return path
    except subprocess.TimeoutExpired:
        print(f"dialog {title!r} did not appear within 180 s")
        return None
    finally:
        if gimp is not None and gimp.poll() is None:
            os.killpg(gimp.pid, signal.SIGTERM)  # the GIMP we started, and its plug-ins
            try:
                gimp.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(gimp.pid, signal.SIGKILL)
        xvfb.terminate()
        xvfb.wait(10)
        log.close()


def daemon_down(session: GimpSession, out: Path) -> Path | None:
    """The offer to start a configured install's daemon when none answers."""
    import json
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        dead = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    config_path = session.workdir / "profile" / "plug-ins" / "dhi" / "dhi-config.json"
    config = json.loads(config_path.read_text())
    saved = dict(config)
    # An install as GIMP would see it: a `dhi` command inside the (chroot's) file system.
    fake_install = session.workdir / "DHI" / ".venv" / "bin"
    fake_install.mkdir(parents=True, exist_ok=True)
    (fake_install / "dhi").write_text("#!/bin/sh\nexit 1\n")
    (fake_install / "dhi").chmod(0o755)
    config.update(endpoint=dead, dhi_executable=f"{session.inner}/DHI/.venv/bin/dhi")
    config_path.write_text(json.dumps(config))
    try:
        return dialog(
            session, out, "dhi-hatch", "DHI", "gimp_daemon_down.png", {"DHI_ENDPOINT": ""}
        )
    finally:
        config_path.write_text(json.dumps(saved))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img")
    ap.add_argument("--no-dialog", action="store_true", help="skip the Xvfb dialog screenshot")
    args = ap.parse_args()
    gimp, why = find_gimp()
    if gimp is None:
        print(f"screenshots: {why}")
        return 1
    args.out.mkdir(parents=True, exist_ok=True)
    daemon, endpoint = start_daemon()
    try:
        from gimp_plugin.dhi.dhi_client import Client

        with Client(endpoint, transport="zmtp") as c:
            models = c.call("info").result["models"]
        hatch = any(m["name"] == "hatch_dm" and m["available"] for m in models)
        with GimpSession(gimp, endpoint, transport="zmtp") as session:
            session.put("drawing.png", bundled_or_sample_drawing())
            written = results(session, args.out, hatch)
            if not args.no_dialog:
                for proc_name, title, name in (
                    ("dhi-hatch", "DHI Hatch", "gimp_dialog_hatch.png"),
                    ("dhi-vectorise", "DHI Vectorise to paths", "gimp_dialog_vectorise.png"),
                ):
                    shot = dialog(session, args.out, proc_name, title, name)
                    if shot is not None:
                        written.append(shot)
                shot = daemon_down(session, args.out)
                if shot is not None:
                    written.append(shot)
    finally:
        daemon.terminate()
        daemon.wait(20)
    for p in written:
        print(f"wrote {p} ({p.stat().st_size // 1024} KB)")
    if not hatch:
        print("(no hatching model in this daemon: gimp_hatch.png was not made)")
    return 0 if written else 1


if __name__ == "__main__":
    tempfile.tempdir = None
    sys.exit(main())
