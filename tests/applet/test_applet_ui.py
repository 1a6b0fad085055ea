"""The real applet window on a real X display (Xvfb), driven by Tk events and xdotool.

Slow tier: each test starts the daemon it needs as a subprocess, and the module starts one
Xvfb. The in-process tests drive the window with `event_generate` (mouse drags, clicks,
keys) and read back what Tk shows; the last one runs `dhi applet` as its own process and
types on it with xdotool, as a user would.
"""

from __future__ import annotations

import gc
import os
import select
import shutil
import subprocess
import sys
import tempfile
import time
import tkinter as tk
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import free_port, start_daemon, stop_daemon

from daemon.client import Client
from daemon.imageio import load_image, save_png

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
# The README's screenshot is refreshed only on request (DHI_UPDATE_SCREENSHOTS=1), so a test
# run never dirties the checkout; otherwise it goes to a scratch file, still written and read.
SCREENSHOT = (
    ROOT / "docs" / "img" / "applet.png"
    if os.environ.get("DHI_UPDATE_SCREENSHOTS") == "1"
    else Path(tempfile.gettempdir()) / f"dhi-applet-{os.getpid()}.png"
)


@pytest.fixture(scope="module")
def xvfb() -> Iterator[str]:
    """A private X server; its display name (":N") is also put in DISPLAY for children."""
    if shutil.which("Xvfb") is None:
        pytest.fail("Xvfb is not installed: apt-get install xvfb (see scripts/debian-packages.txt)")
    # A display number of our own, away from the :0.. range other tools pick by default.
    number = next(n for n in range(173, 999, 7) if not Path(f"/tmp/.X{n}-lock").exists())
    read_fd, write_fd = os.pipe()
    proc = subprocess.Popen(
        # -noreset: without it the server resets when its last client leaves and writes to
        # the -displayfd pipe again.
        ["Xvfb", f":{number}", "-displayfd", str(write_fd), "-screen", "0", "1280x800x24"]
        + ["-nolisten", "tcp", "-noreset"],
        pass_fds=(write_fd,),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    os.close(write_fd)
    ready, _, _ = select.select([read_fd], [], [], 20)
    answer = os.read(read_fd, 64).decode().strip() if ready else ""
    if answer != str(number):
        proc.kill()
        pytest.fail(f"Xvfb :{number} did not start within 20 s")
    display = f":{number}"
    old = os.environ.get("DISPLAY")
    os.environ["DISPLAY"] = display
    yield display
    if old is None:
        os.environ.pop("DISPLAY", None)
    else:
        os.environ["DISPLAY"] = old
    proc.terminate()
    proc.wait(10)
    os.close(read_fd)


@pytest.fixture(autouse=True)
def collect_tk_garbage() -> Iterator[None]:
    """Free each closed applet's Tk objects here, on the main thread: left to a later cyclic
    collection on some worker thread, their __del__ would call into Tk from the wrong thread."""
    yield
    gc.collect()


def pump(root: tk.Tk, until: Callable[[], bool], timeout: float = 15.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        root.update()
        if until():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout} s waiting for {what or until}")


def settle(root: tk.Tk, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        root.update()
        time.sleep(0.01)


def daemon_settings(endpoint: str) -> dict:
    with Client(endpoint, timeout=10) as c:
        return c.call("settings_get").result["settings"]


def cube_contour(size: int = 320) -> np.ndarray:
    """A cube's line drawing, black on white, as GIMP would send a layer (RGBA)."""
    img = np.full((size, size), 255, np.uint8)
    s = size / 320
    pts = {k: (int(x * s), int(y * s)) for k, (x, y) in {
        "a": (90, 130), "b": (190, 110), "c": (250, 140), "d": (150, 165),
        "e": (90, 235), "f": (150, 275), "g": (250, 240),
    }.items()}  # fmt: skip
    for u, v in ("ab", "bc", "cd", "da", "ae", "df", "cg", "ef", "fg"):
        cv2.line(img, pts[u], pts[v], 0, max(2, int(3 * s)), cv2.LINE_AA)
    rgba = np.dstack([img, img, img, np.full_like(img, 255)])
    return rgba


@pytest.fixture(scope="module")
def hatch_daemon(tmp_path_factory: pytest.TempPathFactory):
    """One daemon with a config folder of its own, shared by the tests that do not stop it."""
    tmp = tmp_path_factory.mktemp("applet-daemon")
    d = start_daemon(tmp, "--workers", "2", env={"DHI_CONFIG_DIR": str(tmp / "cfg")})
    yield d
    stop_daemon(d)


def make_app(endpoint: str, **kw):
    from tk_applet.app import AppletApp

    root = tk.Tk(className="DHI")
    root.geometry("+0+0")
    app = AppletApp(root, endpoint, timeout=kw.pop("timeout", 120.0), beat=kw.pop("beat", 0.3))
    return root, app


def drag(widget: tk.Widget, points: list[tuple[float, float]]) -> None:
    x0, y0 = points[0]
    widget.event_generate("<ButtonPress-1>", x=int(x0), y=int(y0), warp=True)
    for x, y in points[1:]:
        widget.event_generate("<B1-Motion>", x=int(x), y=int(y), state=0x100)
        widget.update()
    x1, y1 = points[-1]
    widget.event_generate("<ButtonRelease-1>", x=int(x1), y=int(y1))


def test_applet_drag_texture_apply_and_screenshot(xvfb: str, hatch_daemon) -> None:
    endpoint = hatch_daemon.endpoint
    with Client(endpoint, timeout=10) as c:
        ops = {o["name"] for o in c.call("info").result["operations"]}
        # What the GIMP plug-in does before the artist turns to the applet.
        sketch = load_image(ROOT / "samples" / "contours" / "cube.png")  # a bundled sample
        c.call("contour_put", {"source": "gimp", "name": "cube.png"}, [("image", sketch)])
    root, app = make_app(endpoint)
    try:
        pump(root, lambda: app.connection == "connected", what="the applet to connect")
        pump(root, lambda: app.contour is not None, what="the applet to fetch GIMP's contour")
        assert app.contour_info["source"] == "gimp"
        assert "connected to" in app.status.cget("text")

        # Drag the light around the dial; the preview must follow.
        before = app.preview_pixels()
        path = [
            tuple(round(v) for v in app.dial.to_xy(300 - 10 * i, 20 + 4 * i)) for i in range(10)
        ]
        drag(app.dial, path)
        root.update()
        end_az, end_el = app.dial.from_xy(*path[-1])
        assert (app.azimuth, app.elevation) == (end_az, end_el)
        pump(root, lambda: not app._preview_pending)
        after = app.preview_pixels()
        assert after.shape == before.shape == (256, 256)
        assert np.mean(np.abs(after.astype(int) - before.astype(int))) > 2.0
        from daemon.hatch.gnomon import render_gnomon

        # What Tk shows is the training hint's renderer, pixel for pixel.
        np.testing.assert_array_equal(after, render_gnomon(end_az, end_el, size=256))
        assert app.preview_frames >= 2
        pump(
            root,
            lambda: daemon_settings(endpoint)["azimuth"] == end_az,
            what="the dragged light to reach the daemon",
        )
        assert daemon_settings(endpoint)["elevation"] == end_el

        # Arrow keys nudge the focused dial.
        app.dial.focus_force()
        root.update()
        app.dial.event_generate("<Right>")
        app.dial.event_generate("<Shift-Up>")
        root.update()
        assert app.azimuth == pytest.approx((end_az + 5) % 360)
        assert app.elevation == pytest.approx(end_el + 1)

        # Choose the second texture by clicking its thumbnail.
        pump(root, lambda: len(app.textures) >= 2, what="texture thumbnails")
        name = list(app.textures)[1]
        app.textures[name].event_generate("<Button-1>")
        root.update()
        pump(
            root,
            lambda: daemon_settings(endpoint)["texture"] == name,
            what="the chosen texture to reach the daemon",
        )
        s = daemon_settings(endpoint)
        assert (s["azimuth"], s["elevation"]) == (app.azimuth, app.elevation)

        # Apply: the hatch op, or a clear message while the daemon lacks it.
        app.apply_button.invoke()
        pump(root, lambda: app.job_ticket is None, timeout=120, what="the hatch job")
        models = {m["variant"]: m for m in app.models}
        if "hatch" not in ops or not models.get("dm", {}).get("available"):
            # Without the op or its weights, Apply must say so plainly; nothing to check beyond.
            text = app.message.cget("text")
            assert "no hatch operation" in text or "unavailable" in text, text
            save_png(SCREENSHOT, screenshot(xvfb, root))
            pytest.skip(f"the daemon cannot hatch yet, so no result to check: {text}")
        assert app.result is not None, app.message.cget("text")
        assert app.result.shape[:2] == app.contour.shape[:2]
        assert app.result_info["azimuth"] == pytest.approx(app.azimuth)
        assert app.result_info["texture"] == name
        # The result window shows the hatching: more ink than the contour's own lines.
        from tk_applet import photo

        shown = photo.read_back(app.result_photo)
        assert shown.shape == (300, 300, 3)  # the 384² canvas scaled to fit 300²
        contour_ink = (255 - cv2.cvtColor(photo.to_rgb(app.contour), cv2.COLOR_RGB2GRAY)).mean()
        result_ink = (255 - cv2.cvtColor(app.result, cv2.COLOR_RGB2GRAY)).mean()
        shown_ink = (255 - cv2.cvtColor(shown, cv2.COLOR_RGB2GRAY)).mean()
        assert result_ink > contour_ink + 1.0 and shown_ink > contour_ink + 1.0

        # Clicking the result re-runs with a new seed.
        first_seed = app.seed
        app.result_canvas.event_generate("<Button-1>", x=150, y=150)
        root.update()
        pump(root, lambda: app.job_ticket is None, timeout=120, what="the re-run")
        assert app.seed != first_seed and app.result_info["seed"] == app.seed
        pump(root, lambda: daemon_settings(endpoint)["seed"] == app.seed)

        settle(root, 0.3)
        save_png(SCREENSHOT, screenshot(xvfb, root))
    finally:
        app.close()


def screenshot(display: str, root: tk.Tk) -> np.ndarray:
    from PIL import ImageGrab

    root.update()
    x, y = root.winfo_rootx(), root.winfo_rooty()
    w, h = root.winfo_width(), root.winfo_height()
    img = ImageGrab.grab(bbox=(x, y, x + w, y + h), xdisplay=display)
    return np.asarray(img.convert("RGB"))


def test_applet_bad_inputs_show_messages(xvfb: str, hatch_daemon, tmp_path: Path) -> None:
    from daemon.hatch import tam

    root, app = make_app(hatch_daemon.endpoint)
    try:
        pump(root, lambda: app.connection == "connected")
        # Elevation outside 0-90 in the numeric field: named, not applied, not sent.
        az, el = app.azimuth, app.elevation
        app.el_var.set("95")
        app.el_entry.focus_force()
        root.update()
        app.el_entry.event_generate("<Return>")
        root.update()
        assert "elevation" in app.message.cget("text") and "95" in app.message.cget("text")
        assert app.elevation == el and app.dial.elevation == el
        app.el_var.set("abc")
        assert not app._commit_fields()
        app.el_var.set("12")
        assert app._commit_fields() and app.elevation == 12

        # Texture folders that cannot be a tone set.
        names = list(tam.TEXTURE_SETS)
        good = tam.load_texture_set(names[0])
        cases: dict[str, Callable[[Path], None]] = {
            "wrong_count": lambda f: [save_png(f / f"{i}.png", good[i]) for i in range(3)],
            "unequal": lambda f: [
                save_png(f / f"{i}.png", good[i][: 64 + 8 * i, :64]) for i in range(4)
            ],
            "not_images": lambda f: [
                (f / f"{i}.png").write_bytes(b"this is not a png") for i in range(4)
            ],
            "huge": lambda f: [
                save_png(f / f"{i}.png", np.zeros((5000, 5000) if i == 0 else (64, 64), np.uint8))
                for i in range(4)
            ],
        }
        for label, make in cases.items():
            folder = tmp_path / label
            folder.mkdir()
            make(folder)
            app.say("")
            app._load_texture_folder(str(folder), select=True)
            pump(root, lambda: app.message.cget("text"), timeout=60, what=f"a message ({label})")
            text = app.message.cget("text")
            assert text.startswith("Texture not added"), (label, text)
            assert str(folder) not in app.textures
        missing = tmp_path / "no-such-folder"
        app._load_texture_folder(str(missing), select=True)
        pump(root, lambda: "nor a folder" in app.message.cget("text"))

        # A contour file that is not an image.
        bad = tmp_path / "contour.png"
        bad.write_bytes(b"\x89PNG broken")
        app.load_contour_file(str(bad), "file")
        pump(root, lambda: "Contour not loaded" in app.message.cget("text"))
        assert app.contour_mode == "daemon" and app.contour_info.get("name") != str(bad)

        # The clipboard: text that is no path is refused; a copied file's URI is loaded.
        root.clipboard_clear()
        root.clipboard_append("just some words")
        app.paste()
        assert "clipboard holds no image" in app.message.cget("text")
        good_png = _write_contour(tmp_path)
        root.clipboard_clear()
        root.clipboard_append(f"file://{good_png}")
        app.paste()
        pump(root, lambda: app.contour_mode == "clipboard", what="the pasted contour")
        assert app.contour.shape[:2] == (200, 200)
        assert (app.azimuth, app.elevation) == (az, 12)

        # Light lines on a dark page hatch, and the daemon's warning says to invert the layer.
        models = {m["variant"]: m for m in app.models}
        if models.get("dm", {}).get("available"):
            inverted = cube_contour(200)
            inverted[:, :, :3] = 255 - inverted[:, :, :3]  # the colours, not the alpha
            dark = save_png(tmp_path / "dark.png", inverted)
            app.load_contour_file(str(dark), "file")
            pump(root, lambda: app.contour_info.get("name") == str(dark), what="the dark contour")
            app.apply_button.invoke()
            pump(root, lambda: app.job_ticket is None, timeout=120, what="the hatch job")
            text = app.message.cget("text")
            assert text.startswith("Hatched, but") and "invert the layer" in text, text
    finally:
        app.close()


def test_applet_survives_daemon_down_and_restart(xvfb: str, tmp_path: Path) -> None:
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    env = {"DHI_CONFIG_DIR": str(tmp_path / "cfg")}
    root, app = make_app(endpoint, beat=0.3)
    d = None
    try:
        # No daemon yet: "down", with the command that starts one.
        pump(root, lambda: app.connection == "down", what="the down state")
        text = app.status.cget("text")
        assert "daemon down" in text and f"dhi serve --bind {endpoint}" in text
        # Apply fails with a message; the window keeps answering meanwhile.
        app.load_contour_file(str(_write_contour(tmp_path)), "file")
        pump(root, lambda: app.contour is not None)
        app.apply_button.invoke()
        gaps = _responsiveness(root, lambda: app.job_ticket is None, timeout=30)
        assert "dhi serve" in app.message.cget("text")
        assert max(gaps) < 0.5, f"the Tk loop stalled for {max(gaps):.2f} s"
        app.set_light(10.0, 20.0)  # changed while down: delivered once the daemon is up

        d = start_daemon(tmp_path, endpoint=endpoint, env=env)
        pump(root, lambda: app.connection == "connected", what="reconnection")
        pump(root, lambda: daemon_settings(endpoint)["azimuth"] == 10.0)

        stop_daemon(d)
        pump(root, lambda: app.connection in ("reconnecting", "down"), what="losing the daemon")
        d = start_daemon(tmp_path, endpoint=endpoint, env=env)
        pump(root, lambda: "restarted" in app.message.cget("text"), what="the restart notice")
        assert app.connection == "connected"
        # Settings persisted across the restart, and the applet still shows them.
        assert daemon_settings(endpoint)["elevation"] == 20.0
        assert (app.azimuth, app.elevation) == (10.0, 20.0)
        # The restarted daemon holds no contour: Apply on "what GIMP sent" says so.
        app.contour, app.contour_mode = None, "daemon"
        app.apply_button.invoke()
        pump(root, lambda: app.job_ticket is None, timeout=60)
        assert "no contour image" in app.message.cget("text")
    finally:
        app.close()
        if d is not None:
            stop_daemon(d)


def _write_contour(tmp_path: Path) -> Path:
    return save_png(tmp_path / "cube.png", cube_contour(200))


def _responsiveness(root: tk.Tk, until: Callable[[], bool], timeout: float) -> list[float]:
    """Pump the Tk loop until `until()`, returning the gaps between iterations."""
    gaps, last = [], time.monotonic()
    deadline = last + timeout
    while time.monotonic() < deadline and not until():
        root.update()
        now = time.monotonic()
        gaps.append(now - last)
        last = now
        time.sleep(0.01)
    assert until(), "timed out"
    return gaps or [0.0]


def test_applet_cli_window_driven_by_xdotool(xvfb: str, hatch_daemon) -> None:
    if shutil.which("xdotool") is None:
        pytest.fail("xdotool is not installed (see scripts/debian-packages.txt)")
    endpoint = hatch_daemon.endpoint
    start = daemon_settings(endpoint)
    proc = subprocess.Popen(
        [sys.executable, "-m", "daemon.cli", "applet", "--endpoint", endpoint],
        cwd=ROOT,
        env={**os.environ, "DISPLAY": xvfb},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        wid = subprocess.run(
            ["xdotool", "search", "--sync", "--onlyvisible", "--name", "^DHI applet$"],
            capture_output=True,
            text=True,
            timeout=60,
            check=True,
        ).stdout.split()[0]
        time.sleep(1.5)  # let it connect and adopt the daemon's settings
        subprocess.run(["xdotool", "windowfocus", "--sync", wid], check=True, timeout=20)
        subprocess.run(
            ["xdotool", "key", "--delay", "60", "Right", "Right", "Up"], check=True, timeout=20
        )
        want_az = (start["azimuth"] + 10) % 360
        want_el = min(90.0, start["elevation"] + 5)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            got = daemon_settings(endpoint)
            if (got["azimuth"], got["elevation"]) == (want_az, want_el):
                break
            time.sleep(0.1)
        assert (got["azimuth"], got["elevation"]) == (want_az, want_el)
        assert proc.poll() is None
    finally:
        proc.terminate()
        try:
            out = proc.communicate(timeout=10)[0].decode(errors="replace")
        except subprocess.TimeoutExpired:
            proc.kill()
            out = proc.communicate()[0].decode(errors="replace")
    assert "Traceback" not in out, out
