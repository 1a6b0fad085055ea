"""The applet window: light dial + gnomon preview, textures, model, contour, result, status.

Threads: the Tk main loop owns every widget. Network calls run on `DaemonLink`'s threads and
local file loading on short-lived threads; all of them report through one queue that
`_poll` drains every 30 ms with `after()`. Nothing here waits on the daemon.

Settings sync: every change is pushed to the daemon (`settings_set`), where the GIMP
plug-in's Hatch dialog reads it. Changes made elsewhere (a newer `revision` on the daemon)
are adopted when the user is not in the middle of a change of their own.
"""

from __future__ import annotations

import contextlib
import random
import threading
import time
import tkinter as tk
import urllib.parse
from collections.abc import Callable
from pathlib import Path
from tkinter import filedialog, ttk
from typing import Any

import numpy as np

from daemon.protocol import BadInput
from daemon.settings_ops import MAX_SEED, VARIANTS, check_azimuth, check_elevation, check_seed
from tk_applet import photo, textures
from tk_applet.light_dial import LightDial
from tk_applet.link import (
    CONNECTED,
    CONNECTING,
    DOWN,
    RECONNECTING,
    DaemonLink,
    DoneEvent,
    ProgressEvent,
    StateEvent,
    TaskAborted,
    TaskContext,
)

PREVIEW_SIZE = 256
RESULT_BOX = (300, 300)
CONTOUR_BOX = (120, 90)
POLL_MS = 30
TILES_PER_ROW = 6

STATE_STYLE = {
    CONNECTING: ("#8a6d00", "connecting to"),
    CONNECTED: ("#1d7a2e", "connected to"),
    RECONNECTING: ("#b35c00", "reconnecting to"),
    DOWN: ("#b3261e", "daemon down at"),
}


class LocalEvent:
    """The outcome of a local (non-network) job: loading a PNG or a texture folder."""

    def __init__(self, kind: str, value: Any = None, error: str | None = None, **extra: Any):
        self.kind, self.value, self.error, self.extra = kind, value, error, extra


class AppletApp:
    def __init__(
        self, root: tk.Tk, endpoint: str | None = None, timeout: float = 300.0, beat: float = 1.0
    ) -> None:
        self.root = root
        self.link = DaemonLink(endpoint, timeout=timeout, beat=beat)
        self.events = self.link.events
        root.title("DHI applet")
        root.protocol("WM_DELETE_WINDOW", self.close)

        # The model's inputs, as the user has set them.
        self.azimuth, self.elevation = 135.0, 40.0
        self.texture = ""
        self.variant = "sp"  # the daemon's first choice (daemon/hatch/ops.py PREFERRED_VARIANTS)
        self.seed = 0
        self.known_revision = -1
        self.connection = CONNECTING  # as the window shows it (the link's threads may be ahead)
        self.unsynced = False  # local changes the daemon has not confirmed yet
        self.connected_once = False
        self.models: list[dict[str, Any]] = []

        self.contour: np.ndarray | None = None
        self.contour_info: dict[str, Any] = {}
        self.contour_mode = "daemon"  # "daemon" follows what GIMP last sent; "file"/"clipboard"
        self.result: np.ndarray | None = None
        self.result_info: dict[str, Any] = {}
        self.job_ticket: int | None = None
        self.textures: dict[str, tk.Label] = {}
        self._texture_photos: dict[str, tk.PhotoImage] = {}
        self._preview_pending = False
        self.preview_frames = 0
        self.preview_seconds = 0.0
        self._render = self._find_renderer()
        self._after: dict[str, str] = {}  # pending after() ids, cancelled on close

        self._build()
        self.dial.set_light(self.azimuth, self.elevation)
        self._show_fields()
        self._render_preview()
        self._load_bundled_textures()
        self.link.start()
        self._after["poll"] = self.root.after(POLL_MS, self._poll)
        self.dial.focus_set()

    # ---- layout -------------------------------------------------------------------------

    def _build(self) -> None:
        root = self.root
        root.columnconfigure(2, weight=1)
        pad = {"padx": 6, "pady": 4}

        light = ttk.LabelFrame(root, text="Light")
        light.grid(row=0, column=0, sticky="nsew", **pad)
        self.dial = LightDial(light, size=220, on_change=self._on_dial)
        self.dial.grid(row=0, column=0, columnspan=4, padx=4, pady=4)
        self.az_var = tk.StringVar()
        self.el_var = tk.StringVar()
        ttk.Label(light, text="Azimuth °").grid(row=1, column=0, sticky="e")
        self.az_entry = ttk.Spinbox(
            light, from_=0, to=359, increment=5, width=6, wrap=True, textvariable=self.az_var
        )
        self.az_entry.grid(row=1, column=1, sticky="w")
        ttk.Label(light, text="Elevation °").grid(row=1, column=2, sticky="e")
        self.el_entry = ttk.Spinbox(
            light, from_=0, to=90, increment=5, width=6, textvariable=self.el_var
        )
        self.el_entry.grid(row=1, column=3, sticky="w")
        for entry in (self.az_entry, self.el_entry):
            entry.bind("<Return>", lambda _e: self._commit_fields())
            entry.bind("<KP_Enter>", lambda _e: self._commit_fields())
            entry.bind("<FocusOut>", lambda _e: self._commit_fields())
            entry.configure(command=self._commit_fields)
        ttk.Label(
            light, text="drag · ←/→ azimuth · ↑/↓ elevation · Shift: 1°", foreground="#666"
        ).grid(row=2, column=0, columnspan=4)

        preview = ttk.LabelFrame(root, text="Illumination hint (gnomon)")
        preview.grid(row=0, column=1, sticky="nsew", **pad)
        self.preview_photo = tk.PhotoImage(master=root, width=PREVIEW_SIZE, height=PREVIEW_SIZE)
        self.preview_label = tk.Label(
            preview, image=self.preview_photo, width=PREVIEW_SIZE, height=PREVIEW_SIZE, bd=0
        )
        self.preview_label.grid(row=0, column=0, padx=4, pady=4)
        self.preview_note = ttk.Label(preview, text="", foreground="#666", wraplength=PREVIEW_SIZE)
        self.preview_note.grid(row=1, column=0)

        result = ttk.LabelFrame(root, text="Result: click it to hatch again with a new seed")
        result.grid(row=0, column=2, rowspan=2, sticky="nsew", **pad)
        self.result_canvas = tk.Canvas(
            result,
            width=RESULT_BOX[0],
            height=RESULT_BOX[1],
            background="white",
            highlightthickness=1,
            highlightbackground="#bbb",
            cursor="hand2",
        )
        self.result_canvas.grid(row=0, column=0, columnspan=3, padx=4, pady=4)
        self.result_photo = tk.PhotoImage(master=root, width=1, height=1)
        self.result_item = self.result_canvas.create_image(
            RESULT_BOX[0] // 2, RESULT_BOX[1] // 2, image=self.result_photo
        )
        self.result_text = self.result_canvas.create_text(
            RESULT_BOX[0] // 2,
            RESULT_BOX[1] // 2,
            text="Press Apply to hatch the contour\nwith this light and texture.",
            fill="#888",
            justify="center",
        )
        self.result_canvas.bind("<Button-1>", lambda _e: self.reseed_and_apply())
        self.apply_button = ttk.Button(result, text="Apply", command=self.apply)
        self.apply_button.grid(row=1, column=0, sticky="w", padx=4)
        self.cancel_button = ttk.Button(
            result, text="Cancel", command=self.link.cancel_current, state="disabled"
        )
        self.cancel_button.grid(row=1, column=1, sticky="w")
        ttk.Label(result, text="Seed").grid(row=1, column=2, sticky="e", padx=(12, 0))
        self.seed_var = tk.StringVar(value="0")
        self.seed_entry = ttk.Spinbox(
            result, from_=0, to=MAX_SEED, width=11, textvariable=self.seed_var
        )
        self.seed_entry.grid(row=1, column=3, sticky="w", padx=4)
        self.seed_entry.bind("<Return>", lambda _e: self._commit_seed())
        self.seed_entry.bind("<FocusOut>", lambda _e: self._commit_seed())
        self.progress = ttk.Progressbar(result, mode="determinate", maximum=1.0, length=300)
        self.progress.grid(row=2, column=0, columnspan=4, sticky="ew", padx=4, pady=(6, 0))
        self.stage_label = ttk.Label(result, text="", foreground="#666")
        self.stage_label.grid(row=3, column=0, columnspan=4, sticky="w", padx=4)

        side = ttk.Frame(root)
        side.grid(row=1, column=0, columnspan=2, sticky="nsew", **pad)
        model = ttk.LabelFrame(side, text="Model")
        model.grid(row=0, column=0, sticky="nsew", padx=(0, 6))
        self.variant_var = tk.StringVar(value=self.variant)
        self.variant_buttons: dict[str, ttk.Radiobutton] = {}
        for i, v in enumerate(VARIANTS):
            b = ttk.Radiobutton(
                model,
                text=v.upper(),
                value=v,
                variable=self.variant_var,
                command=self._on_variant,
            )
            b.grid(row=i, column=0, sticky="w", padx=4)
            self.variant_buttons[v] = b

        contour = ttk.LabelFrame(side, text="Contour")
        contour.grid(row=0, column=1, sticky="nsew")
        self.contour_photo = tk.PhotoImage(master=root, width=CONTOUR_BOX[0], height=CONTOUR_BOX[1])
        self.contour_label = tk.Label(
            contour,
            image=self.contour_photo,
            width=CONTOUR_BOX[0],
            height=CONTOUR_BOX[1],
            background="white",
            relief="groove",
        )
        self.contour_label.grid(row=0, column=0, rowspan=3, padx=4, pady=4)
        ttk.Button(contour, text="From GIMP", command=self.fetch_contour).grid(
            row=0, column=1, sticky="ew", padx=4
        )
        ttk.Button(contour, text="Open PNG…", command=self.open_png).grid(
            row=1, column=1, sticky="ew", padx=4
        )
        ttk.Button(contour, text="Paste", command=self.paste).grid(
            row=2, column=1, sticky="ew", padx=4
        )
        self.contour_text = ttk.Label(
            contour, text="none yet: send one from GIMP", foreground="#666", wraplength=260
        )
        self.contour_text.grid(row=3, column=0, columnspan=2, sticky="w", padx=4)

        tex = ttk.LabelFrame(root, text="Texture (four tones, light to dark)")
        tex.grid(row=2, column=0, columnspan=3, sticky="nsew", **pad)
        self.texture_row = ttk.Frame(tex)
        self.texture_row.grid(row=0, column=0, sticky="w")
        ttk.Button(tex, text="Add folder…", command=self.add_texture_folder).grid(
            row=0, column=1, sticky="e", padx=6
        )
        tex.columnconfigure(0, weight=1)

        self.message = tk.Label(root, text="", anchor="w", justify="left", wraplength=880)
        self.message.grid(row=3, column=0, columnspan=3, sticky="ew", padx=8)
        self.status = tk.Label(root, text="", anchor="w", relief="sunken", padx=6)
        self.status.grid(row=4, column=0, columnspan=3, sticky="ew")
        self._show_state(CONNECTING, self.link.endpoint)

    # ---- messages -----------------------------------------------------------------------

    def say(self, text: str, error: bool = False) -> None:
        self.message.configure(text=text, foreground="#b3261e" if error else "#1f3b63")

    def _show_state(self, state: str, detail: str) -> None:
        colour, words = STATE_STYLE[state]
        text = f"● {words} {self.link.endpoint}"
        if state == DOWN:
            text += f" — {self.link.start_hint()}"
        elif state == CONNECTED and self.models:
            names = ", ".join(m["name"] for m in self.models if m.get("available"))
            text += f" — models: {names or 'none loaded'}"
        self.status.configure(text=text, foreground=colour)
        self.state_text = text

    # ---- light --------------------------------------------------------------------------

    def _on_dial(self, azimuth: float, elevation: float, dragging: bool) -> None:
        self.azimuth, self.elevation = azimuth, elevation
        self._show_fields()
        self._schedule_preview()
        self._push()

    def _show_fields(self) -> None:
        self.az_var.set(f"{self.azimuth:g}")
        self.el_var.set(f"{self.elevation:g}")
        self.el_entry.configure(foreground="")
        self.az_entry.configure(foreground="")

    def _commit_fields(self) -> bool:
        """Take the numeric fields; a bad value is named in the message line and not used."""
        ok = True
        try:
            az = check_azimuth(_parse_number(self.az_var.get(), "azimuth"))
            self.az_entry.configure(foreground="")
        except BadInput as exc:
            self.az_entry.configure(foreground="#b3261e")
            self.say(exc.message, error=True)
            ok, az = False, self.azimuth
        try:
            el = check_elevation(_parse_number(self.el_var.get(), "elevation"))
            self.el_entry.configure(foreground="")
        except BadInput as exc:
            self.el_entry.configure(foreground="#b3261e")
            self.say(exc.message, error=True)
            ok, el = False, self.elevation
        if (az, el) != (self.azimuth, self.elevation):
            self.azimuth, self.elevation = az, el
            self.dial.set_light(az, el)
            self._schedule_preview()
            self._push()
        return ok

    def set_light(self, azimuth: float, elevation: float) -> None:
        """Set the light as the dial would (also used by tests and the benchmark)."""
        self.dial.set_light(azimuth, elevation, notify=True)

    # ---- preview ------------------------------------------------------------------------

    @staticmethod
    def _find_renderer() -> Callable[..., np.ndarray] | str:
        try:
            from daemon.hatch.gnomon import render_gnomon
        except ImportError as exc:
            return f"the gnomon renderer is not installed ({exc})"
        return render_gnomon

    def _schedule_preview(self) -> None:
        # Coalesce: however fast the mouse moves, at most one render waits for the idle loop.
        if not self._preview_pending:
            self._preview_pending = True
            self._after["preview"] = self.root.after_idle(self._render_preview)

    def _render_preview(self) -> None:
        self._preview_pending = False
        if isinstance(self._render, str):
            self.preview_note.configure(text=self._render)
            return
        t0 = time.perf_counter()
        try:
            frame = self._render(self.azimuth, self.elevation, size=PREVIEW_SIZE)
        except ValueError as exc:
            self.preview_note.configure(text=f"no preview: {exc}")
            return
        photo.show(self.preview_photo, np.asarray(frame, np.uint8))
        self.preview_seconds += time.perf_counter() - t0
        self.preview_frames += 1
        self.preview_note.configure(text=f"az {self.azimuth:g}°, el {self.elevation:g}°")

    def preview_pixels(self) -> np.ndarray:
        """The preview as Tk shows it, read back from the photo (for tests)."""
        return photo.read_back(self.preview_photo)[:, :, 0]

    # ---- settings sync ------------------------------------------------------------------

    def settings(self) -> dict[str, Any]:
        return {
            "azimuth": self.azimuth,
            "elevation": self.elevation,
            "texture": self.texture,
            "variant": self.variant,
            "seed": self.seed,
        }

    def _push(self) -> None:
        self.unsynced = True  # until the daemon echoes these very settings back
        self.link.push_settings(self.settings())

    def _adopt(self, settings: dict[str, Any]) -> None:
        self.azimuth = float(settings.get("azimuth", self.azimuth))
        self.elevation = float(settings.get("elevation", self.elevation))
        self.dial.set_light(self.azimuth, self.elevation)
        self._show_fields()
        self._schedule_preview()
        self.variant = str(settings.get("variant", self.variant))
        self.variant_var.set(self.variant)
        self.seed = int(settings.get("seed", self.seed))
        self.seed_var.set(str(self.seed))
        texture = str(settings.get("texture", self.texture))
        if texture and texture not in self.textures and texture not in textures.bundled_names():
            self._load_texture_folder(texture, select=True)
        else:
            self.texture = texture
            self._highlight_texture()

    def _on_snapshot(self, event: StateEvent) -> None:
        snap = event.snapshot
        if snap is None:
            return
        first = not self.connected_once or event.restarted
        self.connected_once = True
        revision = int(snap.get("revision", 0))
        if event.pushed is not None:
            self.known_revision = revision  # our own change, echoed back
            if event.pushed == self.settings():
                self.unsynced = False
        elif first and self.unsynced:
            self.known_revision = revision  # the user's change is on its way: it wins
        elif first:
            self.known_revision = revision
            self._adopt(snap["settings"])
        elif revision > self.known_revision and not self.unsynced and not self.dial.dragging:
            self.known_revision = revision
            if snap["settings"] != self.settings():  # not merely our own Apply's echo
                self._adopt(snap["settings"])
                self.say("Settings were changed by another client (GIMP); the applet follows.")
        warning = snap.get("warning", "")
        if warning and warning != self._last_warning:  # once, not at every heartbeat
            self.say(f"Daemon: {warning}", error=True)
        self._last_warning = warning
        # Follow the contour GIMP last sent, when that is the chosen source.
        contours = snap.get("contours") or []
        if self.contour_mode == "daemon" and contours:
            newest = contours[0]
            if newest.get("time") != self.contour_info.get("time") and not self._fetching:
                self.fetch_contour(quiet=True)

    _fetching = False
    _last_warning = ""

    # ---- model variant ------------------------------------------------------------------

    def _on_variant(self) -> None:
        self.variant = self.variant_var.get()
        self._push()
        for m in self.models:
            if str(m.get("variant", "")).lower() == self.variant and not m.get("available"):
                self.say(f"{m['name']} is unavailable: {m.get('reason', '')}", error=True)

    def _show_models(self, models: list[dict[str, Any]]) -> None:
        self.models = models
        for v, button in self.variant_buttons.items():
            mine = [m for m in models if str(m.get("variant", "")).lower() == v]
            if not mine:
                button.configure(text=f"{v.upper()}  (no model loaded)")
            else:
                m = mine[0]
                state = "" if m.get("available") else "  (unavailable)"
                button.configure(text=f"{v.upper()}  {m['name']}{state}")
        self._show_state(self.link.state, self.link.endpoint)

    # ---- textures -----------------------------------------------------------------------

    def _load_bundled_textures(self) -> None:
        names = textures.bundled_names()
        if not names:
            ttk.Label(
                self.texture_row,
                text="no bundled texture sets (daemon.hatch.tam is missing)",
                foreground="#b3261e",
            ).grid(row=0, column=0)
            return
        for name in names:
            self._texture_tile(name)  # in catalogue order, whichever loads first
            self._load_texture_folder(name, select=False)

    def _load_texture_folder(self, name_or_folder: str, select: bool) -> None:
        # Threads get the queue, never `self`: a Tk object must not be freed off the main thread.
        events = self.events

        def work() -> None:
            try:
                strip = photo.texture_strip(textures.load(name_or_folder))
                events.put(LocalEvent("texture", strip, key=name_or_folder, select=select))
            except textures.TextureError as exc:
                events.put(LocalEvent("texture", error=str(exc), key=name_or_folder))
            except Exception as exc:  # noqa: BLE001 - any failure becomes a message
                events.put(
                    LocalEvent("texture", error=f"{type(exc).__name__}: {exc}", key=name_or_folder)
                )

        threading.Thread(target=work, name="dhi-applet-texture", daemon=True).start()

    def add_texture_folder(self) -> None:
        folder = filedialog.askdirectory(
            parent=self.root, title="A folder with one image per tone (light to dark)"
        )
        if folder:
            self.say(f"Checking {folder}…")
            self._load_texture_folder(folder, select=True)

    def _on_texture_loaded(self, ev: LocalEvent) -> None:
        key = ev.extra["key"]
        if ev.error:
            self.say(f"Texture not added: {ev.error}", error=True)
            return
        photo_obj = photo.new_photo(self.root, ev.value)
        self._texture_photos[key] = photo_obj
        self._texture_tile(key).configure(image=photo_obj)
        if ev.extra.get("select"):
            self.choose_texture(key)
            if key not in textures.bundled_names():
                self.say(f"Texture folder {key} added.")
        else:
            self._highlight_texture()

    def _texture_tile(self, key: str) -> tk.Label:
        if key not in self.textures:
            tile = tk.Label(
                self.texture_row,
                text=textures.label(key),
                compound="top",
                bd=3,
                relief="flat",
                padx=3,
                pady=2,
                cursor="hand2",
            )
            n = len(self.textures)
            tile.grid(row=n // TILES_PER_ROW, column=n % TILES_PER_ROW, padx=3, pady=2)
            tile.bind("<Button-1>", lambda _e, k=key: self.choose_texture(k))
            self.textures[key] = tile
        return self.textures[key]

    def choose_texture(self, key: str) -> None:
        self.texture = key
        self._highlight_texture()
        self._push()

    def _highlight_texture(self) -> None:
        shown = self.texture or next(iter(self.textures), "")
        for key, tile in self.textures.items():
            on = key == shown
            tile.configure(
                relief="solid" if on else "flat",
                background="#3d6fb6" if on else "#d9d9d9",
                foreground="white" if on else "black",
            )

    # ---- contour sources ----------------------------------------------------------------

    def fetch_contour(self, quiet: bool = False) -> None:
        """The most recent contour any client (GIMP) sent to the daemon."""
        self._fetching = True

        def task(ctx: TaskContext) -> Any:
            return ctx.call("contour_get")

        self.link.submit("contour" if not quiet else "contour-quiet", task)

    def open_png(self) -> None:
        path = filedialog.askopenfilename(
            parent=self.root,
            title="Open a contour drawing",
            filetypes=[("Images", "*.png *.jpg *.jpeg *.tif *.tiff *.webp"), ("All files", "*")],
        )
        if path:
            self.load_contour_file(path, "file")

    def load_contour_file(self, path: str, mode: str) -> None:
        events = self.events

        def work() -> None:
            from daemon.imageio import ImageError, load_image

            try:
                img = load_image(path)
                events.put(LocalEvent("contour-file", img, path=path, mode=mode))
            except ImageError as exc:
                events.put(LocalEvent("contour-file", error=str(exc)))

        threading.Thread(target=work, name="dhi-applet-png", daemon=True).start()

    def paste(self) -> None:
        """Tk's clipboard holds text on X11; a copied file (path or file:// URI) works, and
        an image/png selection where the owner offers one."""
        try:
            text = self.root.clipboard_get()
        except tk.TclError:
            text = ""
        for line in text.splitlines():
            line = line.strip()
            if line.startswith("file://"):
                line = urllib.parse.unquote(urllib.parse.urlparse(line).path)
            if line and Path(line).is_file():
                self.load_contour_file(line, "clipboard")
                return
        try:
            raw = self.root.clipboard_get(type="image/png")
        except tk.TclError:
            raw = ""
        data = _selection_bytes(raw)
        if data.startswith(b"\x89PNG"):
            self._contour_from_png_bytes(data)
            return
        self.say(
            "The clipboard holds no image and no path to one. Tk can read text from the "
            "clipboard: copy the file itself (or its path), or use Open PNG….",
            error=True,
        )

    def _contour_from_png_bytes(self, data: bytes) -> None:
        import io

        from PIL import Image

        from daemon.imageio import pil_to_array

        try:
            with Image.open(io.BytesIO(data)) as im:
                im.load()
                self._set_contour(pil_to_array(im), {"source": "clipboard", "name": "pasted"})
                self.contour_mode = "clipboard"
        except Exception as exc:  # noqa: BLE001
            self.say(f"The clipboard image could not be read: {exc}", error=True)

    def _set_contour(self, image: np.ndarray, info: dict[str, Any]) -> None:
        self.contour = image
        self.contour_info = info
        thumb = photo.fit(photo.to_rgb(image), *CONTOUR_BOX)
        photo.show(self.contour_photo, thumb)
        h, w = image.shape[:2]
        name = info.get("name") or ""
        self.contour_text.configure(
            text=f"{info.get('source', '?')}{' · ' + name if name else ''} · {w}×{h}"
        )

    # ---- hatching -----------------------------------------------------------------------

    def _commit_seed(self) -> bool:
        try:
            value = int(self.seed_var.get().strip())
            self.seed = check_seed(value)
        except (ValueError, BadInput):
            self.say(f"Seed must be a whole number from 0 to {MAX_SEED}.", error=True)
            return False
        self._push()
        return True

    def reseed_and_apply(self) -> None:
        if self.job_ticket is not None:
            return
        self.seed = random.randrange(MAX_SEED + 1)
        self.seed_var.set(str(self.seed))
        self._push()
        self.apply()

    def apply(self) -> None:
        """Hatch the contour with the current settings, on the job thread."""
        if self.job_ticket is not None:
            self.say("A hatch job is already running; wait for it or press Cancel.")
            return
        if not self._commit_fields() or not self._commit_seed():
            return
        settings = self.settings()
        if not settings["texture"] and self.textures:
            settings["texture"] = next(iter(self.textures))
        local = self.contour if self.contour_mode != "daemon" else None
        bundled = set(textures.bundled_names())
        local_info = dict(self.contour_info)  # the task runs on another thread: no `self`

        def task(ctx: TaskContext) -> dict[str, Any]:
            image, info = local, local_info
            if image is None:
                ctx.progress(0.0, "fetching the contour GIMP sent")
                got = ctx.call("contour_get")
                image, info = got.buffers["image"], got.result
            ctx.call("settings_set", settings)
            ctx.progress(0.0, "hatching")
            tones = None
            if settings["texture"] and settings["texture"] not in bundled:
                try:  # loaded again: the folder may have changed since it was added
                    tones = textures.load(settings["texture"])
                except textures.TextureError as exc:
                    raise TaskAborted(f"texture folder: {exc}") from None
            args, buffers = hatch_request(settings, image, tones)
            reply = ctx.call("hatch", args, buffers, report_progress=True)
            return {"contour": image, "info": info, "reply": reply, "settings": settings}

        self.job_ticket = self.link.submit("hatch", task)
        self.apply_button.configure(state="disabled")
        self.cancel_button.configure(state="normal")
        self.progress.configure(value=0.0)
        self.stage_label.configure(text="starting…")
        self.say(
            f"Hatching: light az {settings['azimuth']:g}°, el {settings['elevation']:g}°, "
            f"texture {textures.label(settings['texture']) or 'default'}, "
            f"{settings['variant'].upper()}, seed {settings['seed']}"
        )

    def _on_hatch_done(self, ev: DoneEvent) -> None:
        self.job_ticket = None
        self.apply_button.configure(state="normal")
        self.cancel_button.configure(state="disabled")
        if ev.error is not None:
            self.progress.configure(value=0.0)
            self.stage_label.configure(text="")
            if ev.code == "unknown_op":
                self.say(
                    "This daemon has no hatch operation yet (the hatching model is not "
                    "installed). Your settings were saved to the daemon; GIMP's Hatch dialog "
                    "will use them.",
                    error=True,
                )
            elif ev.error == "cancelled":
                self.say("Hatching cancelled.")
            else:
                self.say(f"Hatching failed: {ev.error}", error=True)
            return
        value = ev.value
        reply = value["reply"]
        layer = pick_layer(reply.buffers)
        if layer is None:
            self.say("The daemon's hatch reply held no image.", error=True)
            return
        if self.contour_mode == "daemon":
            self._set_contour(value["contour"], value["info"])
        self.result = photo.composite(value["contour"], layer)
        self.result_info = {**value["settings"], **reply.result}
        photo.show(self.result_photo, photo.fit(self.result, *RESULT_BOX))
        self.result_canvas.itemconfigure(self.result_text, text="")
        self.progress.configure(value=1.0)
        s = value["settings"]
        self.stage_label.configure(
            text=f"done: az {s['azimuth']:g}°, el {s['elevation']:g}°, seed {s['seed']}"
        )
        warnings = reply.result.get("warnings") or []  # e.g. a contour that is mostly ink
        if warnings:
            self.say("Hatched, but " + " ".join(warnings), error=True)
        else:
            self.say("Hatched. Click the result for another seed.")

    # ---- the event pump -----------------------------------------------------------------

    def _poll(self) -> None:
        try:
            for _ in range(200):
                try:
                    ev = self.events.get_nowait()
                except Exception:  # noqa: BLE001 - queue.Empty
                    break
                self._dispatch(ev)
        finally:
            self._after["poll"] = self.root.after(POLL_MS, self._poll)

    def _dispatch(self, ev: Any) -> None:
        if isinstance(ev, StateEvent):
            was, self.connection = self.connection, ev.state
            if ev.state == CONNECTED and (was != CONNECTED or ev.restarted):
                self.link.call("info", "info")
                if ev.restarted:
                    self.say(
                        "The daemon restarted: settings were reloaded from its settings file; "
                        "send the contour from GIMP again if it is needed.",
                        error=True,
                    )
                elif was in (DOWN, RECONNECTING):
                    self.say("Connected to the daemon again.")
            self._show_state(ev.state, ev.detail)
            if ev.state == CONNECTED:
                self._on_snapshot(ev)
        elif isinstance(ev, ProgressEvent):
            if ev.ticket == self.job_ticket:
                self.progress.configure(value=max(0.0, min(1.0, ev.fraction)))
                self.stage_label.configure(text=ev.stage)
        elif isinstance(ev, DoneEvent):
            self._on_done(ev)
        elif isinstance(ev, LocalEvent):
            if ev.kind == "texture":
                self._on_texture_loaded(ev)
            elif ev.kind == "contour-file":
                if ev.error:
                    self.say(f"Contour not loaded: {ev.error}", error=True)
                else:
                    self.contour_mode = ev.extra["mode"]
                    path = ev.extra["path"]
                    self._set_contour(ev.value, {"source": ev.extra["mode"], "name": path})
                    self.say(f"Contour loaded from {path}.")

    def _on_done(self, ev: DoneEvent) -> None:
        if ev.kind == "hatch":
            self._on_hatch_done(ev)
        elif ev.kind in ("contour", "contour-quiet"):
            self._fetching = False
            if ev.error is not None:
                if ev.kind == "contour":
                    self.say(ev.error, error=True)
                return
            self.contour_mode = "daemon"
            self._set_contour(ev.value.buffers["image"], ev.value.result)
            if ev.kind == "contour":
                self.say("Contour taken from the daemon (the image GIMP sent last).")
        elif ev.kind == "info":
            if ev.error is None:
                self._show_models(ev.value.result.get("models") or [])
        elif ev.kind == "settings" and ev.error is not None:
            self.unsynced = False
            self.say(f"The daemon refused the settings: {ev.error}", error=True)

    def close(self) -> None:
        self.link.stop()
        for after_id in self._after.values():  # a callback left queued would outlive its Tk
            with contextlib.suppress(tk.TclError):
                self.root.after_cancel(after_id)
        self.root.destroy()


# ---- helpers without Tk -----------------------------------------------------------------


def _parse_number(text: str, name: str) -> float:
    try:
        return float(text.strip().rstrip("°"))
    except ValueError:
        raise BadInput(f'setting "{name}" must be a number of degrees, got {text!r}') from None


def _selection_bytes(raw: Any) -> bytes:
    """Tk hands a non-text X selection over as text or as a list of hex numbers."""
    if isinstance(raw, bytes):
        return raw
    if not isinstance(raw, str) or not raw:
        return b""
    words = raw.split()
    if words and all(w.startswith("0x") for w in words[:8]):
        try:
            return bytes(int(w, 16) & 0xFF for w in words)
        except ValueError:
            return b""
    return raw.encode("latin-1", errors="ignore")


# The hatch op's buffer names for a texture sent as images, light to dark: the same as
# daemon.hatch.ops.TEXTURE_BUFFERS (a test checks), spelled out so the applet needs no torch.
TEXTURE_BUFFERS = ("tex_high", "tex_mid", "tex_shade", "tex_shadow")


def hatch_request(
    settings: dict[str, Any], image: np.ndarray, folder_tones: np.ndarray | None = None
) -> tuple[dict[str, Any], list[tuple[str, np.ndarray]]]:
    """The `hatch` op's arguments and buffers: a bundled texture goes by name, a user's
    folder as one buffer per tone (the daemon may not see the applet's files)."""
    args = {k: settings[k] for k in ("azimuth", "elevation", "variant", "seed")}
    buffers: list[tuple[str, np.ndarray]] = [("image", np.ascontiguousarray(image))]
    if folder_tones is not None:
        for name, tone in zip(TEXTURE_BUFFERS, folder_tones, strict=True):
            buffers.append((name, np.ascontiguousarray(tone)[:, :, None]))
    elif settings["texture"]:
        args["texture"] = settings["texture"]
    return args, buffers


def pick_layer(buffers: dict[str, np.ndarray]) -> np.ndarray | None:
    """The hatching layer in a hatch reply: the buffer named "layer", else the first RGBA one."""
    if "layer" in buffers:
        return buffers["layer"]
    for arr in buffers.values():
        if arr.ndim == 3 and arr.shape[2] == 4:
            return arr
    return next(iter(buffers.values()), None)


def run_applet(endpoint: str | None = None, timeout: float = 300.0) -> int:
    try:
        root = tk.Tk(className="DHI")
    except tk.TclError as exc:
        import sys

        print(f"dhi applet: cannot open the X display: {exc}", file=sys.stderr)
        return 2
    app = AppletApp(root, endpoint, timeout)
    try:
        root.mainloop()
    except KeyboardInterrupt:
        app.close()
    return 0
