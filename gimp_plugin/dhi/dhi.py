#!/usr/bin/env python3
"""DHI for GIMP 3: Filters ▸ DHI ▸ Hatch…, Vectorise to paths, Send to plotter…, Export….

A thin client: it reads the active layer (or the selection's bounding box within it)
through GEGL as bytes, composites alpha on white, sends it to the local DHI daemon
(protocol v1 over pyzmq, or the bundled pure-Python ZMTP client), and turns the reply
into a new layer above the source, or GIMP paths, or a file, in one undo step.

It runs in GIMP's own Python with only the standard library and `gi`; the models,
numpy and torch live in the daemon (`dhi serve`). Every wait is bounded, so GIMP never
hangs on a missing or stuck daemon; cancelling GIMP's progress kills this process,
which closes the connection, and the daemon then cancels the job.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import time
from typing import Any

HERE = os.path.dirname(os.path.abspath(__file__))
if HERE not in sys.path:
    sys.path.insert(0, HERE)  # dhi_client.py, zmtp.py and pixels.py sit next to this file

import gi  # noqa: E402

gi.require_version("Gimp", "3.0")
gi.require_version("GimpUi", "3.0")
gi.require_version("Gegl", "0.4")
import dhi_client  # noqa: E402
import pixels  # noqa: E402
from dhi_client import Buffer, DaemonError, DaemonUnavailable, Progress  # noqa: E402
from gi.repository import Gegl, Gimp, GLib, GObject  # noqa: E402

PLUG_IN_VERSION = "0.1.0"
MENU = "<Image>/Filters/DHI"
AUTHOR = "DHI contributors"

HATCH = "dhi-hatch"
VECTORISE = "dhi-vectorise"
PLOT = "dhi-send-to-plotter"
EXPORT = "dhi-export"
PROCEDURES = [HATCH, VECTORISE, PLOT, EXPORT]

# The plug-in's own ceiling, whatever the daemon allows: a region this big already costs
# GIMP's Python a few hundred MB of bytes objects.
PLUGIN_MAX_PIXELS = 64 * 1024 * 1024

VARIANTS = [("sp", "SP (split)"), ("dm", "DM (direct)"), ("se", "SE (squeeze-excite)")]
DEFAULT_VARIANT = "sp"  # the daemon's first choice too (daemon/hatch/ops.py PREFERRED_VARIANTS)
RW = GObject.ParamFlags.READWRITE


class UserError(Exception):
    """Something the artist can fix; the message says how. Shown as GIMP's error dialog."""

    def __init__(self, message: str, calling: bool = False) -> None:
        super().__init__(message)
        self.calling = calling  # CALLING_ERROR (bad arguments) vs EXECUTION_ERROR


# ---- small GIMP helpers ------------------------------------------------------------------


def _error(procedure: Gimp.Procedure, message: str, calling: bool = False) -> Any:
    status = Gimp.PDBStatusType.CALLING_ERROR if calling else Gimp.PDBStatusType.EXECUTION_ERROR
    return procedure.new_return_values(status, GLib.Error(message))


def _success(procedure: Gimp.Procedure, *values: Any) -> Any:
    result = procedure.new_return_values(Gimp.PDBStatusType.SUCCESS, GLib.Error())
    for i, value in enumerate(values, start=1):
        result.remove(i)  # new_return_values filled in defaults; replace them in place
        result.insert(i, _gvalue(value))
    return result


class Session:
    """The daemon client and progress bar of one procedure run, closed whatever happens."""

    def __init__(self) -> None:
        self.client: dhi_client.Client | None = None
        self.progress: GimpProgress | None = None


def guarded(action: str):
    """Run a procedure with a Session; UserError and DaemonError become GIMP error returns.

    Every DHI procedure needs the same ending: a message that says what to do, the progress
    bar ended and the connection closed (a plot handed over goes on in the daemon)."""

    def wrap(body):
        @functools.wraps(body)
        def run(procedure, run_mode, image, drawables, config, _data):
            session = Session()
            try:
                return body(procedure, run_mode, image, drawables, config, session)
            except UserError as exc:
                return _error(procedure, str(exc), exc.calling)
            except DaemonError as exc:
                return _error(procedure, f"DHI {action} failed: {exc.message}")
            finally:
                if session.progress is not None:
                    session.progress.end()
                if session.client is not None:
                    session.client.close()

        return run

    return wrap


def _gvalue(value: Any) -> GObject.Value:
    if isinstance(value, GObject.Value):
        return value
    if isinstance(value, bool):
        return GObject.Value(GObject.TYPE_BOOLEAN, value)
    if isinstance(value, int):
        return GObject.Value(GObject.TYPE_INT, value)
    if isinstance(value, str):
        return GObject.Value(GObject.TYPE_STRING, value)
    if isinstance(value, Gimp.Layer):
        return GObject.Value(Gimp.Layer, value)
    if value is None or isinstance(value, Gimp.Path):
        return GObject.Value(Gimp.Path, value)
    raise TypeError(f"no GValue for {type(value).__name__}")


class GimpProgress:
    """Feeds daemon progress events into GIMP's progress bar, mapped into [lo, hi]."""

    def __init__(self, title: str) -> None:
        Gimp.progress_init(title)
        self.title = title
        self.lo, self.hi = 0.0, 1.0
        self._stage = ""

    def span(self, lo: float, hi: float, text: str = "") -> None:
        self.lo, self.hi = lo, hi
        Gimp.progress_update(lo)
        if text:
            Gimp.progress_set_text(f"{self.title}: {text}")

    def __call__(self, event: Progress) -> None:
        Gimp.progress_update(self.lo + (self.hi - self.lo) * min(1.0, max(0.0, event.fraction)))
        if event.stage and event.stage != self._stage:
            self._stage = event.stage
            Gimp.progress_set_text(f"{self.title}: {event.stage}")

    def end(self) -> None:
        Gimp.progress_end()


class Timings:
    """Where a run's time goes; appended as one JSON line to $DHI_TIMINGS when it is set.

    The benchmark (benchmarks/bench_gimp_roundtrip.py) reads these lines; "inference"
    is the daemon's own time for the op, so transport = the call's wall time minus it.
    """

    def __init__(self, action: str) -> None:
        self.action = action
        self.t0 = time.perf_counter()
        self.parts: dict[str, float] = {}
        self._mark = self.t0

    def lap(self, key: str) -> None:
        now = time.perf_counter()
        self.parts[key] = self.parts.get(key, 0.0) + now - self._mark
        self._mark = now

    def write(self, **extra: Any) -> None:
        path = os.environ.get("DHI_TIMINGS")
        if not path:
            return
        import json

        row = {"action": self.action, "total": time.perf_counter() - self.t0, **self.parts, **extra}
        with contextlib.suppress(OSError), open(path, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(row) + "\n")


# ---- the daemon connection ---------------------------------------------------------------


def _config() -> dict[str, Any]:
    return dhi_client.load_config(HERE)


def _ask_yes_no(title: str, text: str) -> bool:
    """A modal question (interactive runs only)."""
    gi.require_version("Gtk", "3.0")
    from gi.repository import GimpUi, Gtk

    GimpUi.init("dhi")  # GTK must be up; a second call is a no-op
    dialog = Gtk.MessageDialog(
        title="DHI",
        message_type=Gtk.MessageType.QUESTION,
        buttons=Gtk.ButtonsType.YES_NO,
        text=title,
    )
    dialog.format_secondary_text(text)
    answer = dialog.run()
    dialog.destroy()
    while Gtk.events_pending():
        Gtk.main_iteration()
    return answer == Gtk.ResponseType.YES


def connect(endpoint_arg: str, run_mode: Gimp.RunMode, connect_timeout: float = 5.0):
    """A connected client, or UserError naming the exact `dhi serve` command.

    In interactive runs, when the installer's config names a DHI install, offer to
    start the daemon (detached, so it outlives GIMP) and wait for it, bounded.
    """
    config = _config()
    endpoint = dhi_client.resolve_endpoint(endpoint_arg, config)
    transport = os.environ.get("DHI_TRANSPORT") or config.get("transport") or "auto"
    try:
        client = dhi_client.Client(endpoint, transport=transport, connect_timeout=connect_timeout)
    except ValueError as exc:
        raise UserError(f"The DHI endpoint is not usable: {exc}", calling=True) from None
    try:
        client.connect()
        return client
    except DaemonUnavailable as exc:
        message = exc.message
        cmd = dhi_client.daemon_command(config, endpoint)
        if cmd is None or run_mode != Gimp.RunMode.INTERACTIVE:
            if cmd is not None:
                message += f"\n\n(Your DHI install can be started with: {' '.join(cmd)})"
            raise UserError(message) from None
        if not _ask_yes_no(
            "The DHI daemon is not running",
            f"Nothing answered at {endpoint}.\n\nStart it now from your DHI install?\n\n"
            f"    {' '.join(cmd)}",
        ):
            raise UserError(message) from None
    log_path = os.path.join(GLib.get_user_cache_dir(), "dhi", "daemon.log")
    Gimp.progress_init("Starting the DHI daemon…")
    try:
        dhi_client.start_daemon(
            config, endpoint, log_path, on_wait=lambda _s: Gimp.progress_pulse()
        )
    except DaemonUnavailable as exc:
        raise UserError(exc.message) from None
    finally:
        Gimp.progress_end()
    client = dhi_client.Client(endpoint, transport=transport, connect_timeout=connect_timeout)
    try:
        client.connect()
    except DaemonUnavailable as exc:
        raise UserError(exc.message) from None
    return client


def require_op(client: dhi_client.Client, op: str, feature: str) -> None:
    if not client.has(op):
        raise UserError(
            f'The DHI daemon at {client.endpoint} has no "{op}" operation, which {feature} '
            "needs. Update DHI (git pull, then `make demo`) and restart `dhi serve`; "
            "`dhi info` lists the operations a daemon has."
        )


# ---- reading the input -------------------------------------------------------------------


def pick_layer(image: Gimp.Image, drawables: list) -> Gimp.Layer:
    """Exactly one layer (not a mask or channel) of an RGB or grey image."""
    if image.get_base_type() == Gimp.ImageBaseType.INDEXED:
        raise UserError(
            "DHI works on RGB and grayscale images, and this one is indexed (a palette). "
            "Convert it with Image ▸ Mode ▸ RGB (or Grayscale) and run the filter again.",
            calling=True,
        )
    if len(drawables) != 1:
        what = "no layer is" if not drawables else f"{len(drawables)} layers are"
        raise UserError(
            f"DHI works on one layer at a time, and {what} selected. Click exactly one "
            "layer in the Layers dialog and run the filter again.",
            calling=True,
        )
    drawable = drawables[0]
    if isinstance(drawable, Gimp.LayerMask):
        raise UserError(
            "A layer mask is selected. Click the layer's thumbnail (not its mask) in the "
            "Layers dialog and run the filter again.",
            calling=True,
        )
    if not isinstance(drawable, Gimp.Layer):
        raise UserError(
            "A channel is selected, not a layer. Select the drawing's layer in the Layers "
            "dialog and run the filter again.",
            calling=True,
        )
    return drawable


def tell_warnings(action: str, result: dict[str, Any]) -> None:
    """The daemon's warnings about a job that still succeeded, as GIMP messages."""
    for warning in result.get("warnings") or []:
        Gimp.message(f"DHI {action}: {warning}")


def region_of(image: Gimp.Image, layer: Gimp.Layer) -> pixels.Region:
    """The selection's bounding box within the layer, or the whole layer without one."""
    ok, x, y, w, h = layer.mask_intersect()
    _, ox, oy = layer.get_offsets()
    if not ok or w < 1 or h < 1:
        raise UserError(
            f'The selection does not touch the layer "{layer.get_name()}". Select part of '
            "the drawing, or choose Select ▸ None to use the whole layer, and run it again.",
            calling=True,
        )
    region = pixels.Region(x, y, w, h, ox, oy)
    try:  # before any pixel is read, and before the daemon is even asked
        pixels.check_size(region.width, region.height, PLUGIN_MAX_PIXELS)
    except pixels.SizeError as exc:
        raise UserError(str(exc), calling=True) from None
    return region


def babl_encoding(drawable: Gimp.Drawable) -> str:
    """The drawable's own pixel format, e.g. "R'G'B'A u8" or "RGB u16" ("" if unknown)."""
    try:
        gi.require_version("Babl", "0.1")
        from gi.repository import Babl

        return str(Babl.format_get_encoding(drawable.get_format()) or "")
    except (ImportError, ValueError, AttributeError, TypeError):
        return ""


def selection_mask(image: Gimp.Image, region: pixels.Region) -> bytes | None:
    """Coverage (0..255) of the selection over the region, or None without a selection."""
    if Gimp.Selection.is_empty(image):
        return None
    rect = Gegl.Rectangle.new(region.image_x, region.image_y, region.width, region.height)
    buf = image.get_selection().get_buffer()
    mask = bytes(buf.get(rect, 1.0, pixels.FORMAT_MASK, Gegl.AbyssPolicy.NONE))
    if mask.count(0) == len(mask):
        raise UserError(
            "The selection is empty inside this layer (fully transparent). Select part of "
            "the drawing, or choose Select ▸ None, and run it again.",
            calling=True,
        )
    return mask


def read_drawing(
    image: Gimp.Image, layer: Gimp.Layer, client: dhi_client.Client
) -> tuple[pixels.Region, Buffer, bytes | None, dict[str, float]]:
    """Region, the "image" buffer on white (grey or RGB), selection mask, timings (s).

    Pixels are read in the layer's own colour family (babl's u8 fast paths: about 11 ms
    for 1024² RGBA, where RGB -> Y'A u8 takes 170 ms); an RGB drawing goes to the daemon
    as RGB, which turns it grey itself. Alpha, and the selection's coverage, are
    composited on white: transparent or unselected pixels are paper.
    """
    region = region_of(image, layer)
    limit = min(PLUGIN_MAX_PIXELS, client.max_pixels())
    try:
        pixels.check_size(region.width, region.height, limit)
    except pixels.SizeError as exc:
        raise UserError(str(exc), calling=True) from None
    encoding = babl_encoding(layer)
    fmt, kind = pixels.gimp_read_plan(encoding, layer.is_gray())
    t0 = time.perf_counter()
    rect = Gegl.Rectangle.new(region.x, region.y, region.width, region.height)
    raw = bytes(layer.get_buffer().get(rect, 1.0, fmt, Gegl.AbyssPolicy.NONE))
    mask = selection_mask(image, region)
    t1 = time.perf_counter()
    if kind == "u16":
        raw, channels = pixels.u16_to_u8(raw, encoding)
    elif kind == "u8":
        channels = pixels.NATIVE_U8[encoding]
    else:
        channels = 2 if fmt == pixels.FORMAT_GRAY_ALPHA else 4
    has_alpha = channels in (2, 4)
    if mask is not None:
        if has_alpha:
            raw = pixels.apply_mask(raw, channels, mask)
        else:  # the selection's coverage becomes the alpha to composite with
            raw = pixels.interleave([*pixels.deinterleave(raw, channels), mask])
            channels, has_alpha = channels + 1, True
    on_white = pixels.composite_on_white(raw, channels) if has_alpha else raw
    t2 = time.perf_counter()
    colours = channels - 1 if has_alpha else channels
    buf = Buffer("image", "uint8", (region.height, region.width, colours), on_white)
    return region, buf, mask, {"gegl_read": t1 - t0, "convert_in": t2 - t1}


# ---- writing results ---------------------------------------------------------------------


def add_layer(
    image: Gimp.Image,
    above: Gimp.Layer,
    name: str,
    region: pixels.Region,
    data: bytes,
    fmt: str,
) -> Gimp.Layer:
    """A new layer over `region`, directly above `above` (same parent group)."""
    kind = (
        Gimp.ImageType.GRAYA_IMAGE
        if image.get_base_type() == Gimp.ImageBaseType.GRAY
        else Gimp.ImageType.RGBA_IMAGE
    )
    layer = Gimp.Layer.new(
        image, name, region.width, region.height, kind, 100.0, Gimp.LayerMode.NORMAL
    )
    parent = above.get_parent()
    image.insert_layer(layer, parent, image.get_item_position(above))
    layer.set_offsets(region.image_x, region.image_y)
    if fmt == pixels.FORMAT_RGBA:  # write in the layer's own format where that is cheaper
        fmt, data = pixels.gimp_write_plan(babl_encoding(layer), data)
    buf = layer.get_buffer()
    buf.set(Gegl.Rectangle.new(0, 0, region.width, region.height), fmt, data)
    buf.flush()  # the bindings need it, or the pixels may never reach GIMP
    layer.update(0, 0, region.width, region.height)
    return layer


def result_buffer(
    reply: dhi_client.Reply,
    names: tuple[str, ...],
    region: pixels.Region,
    dtypes: tuple[str, ...] = ("uint8",),
) -> Buffer:
    for name in names:
        buf = reply.buffers.get(name)
        if buf is not None:
            break
    else:
        got = sorted(reply.buffers) or "none"
        raise UserError(f"The daemon's reply has no {names[0]!r} image (it sent {got}).")
    if (buf.height, buf.width) != (region.height, region.width) or buf.dtype not in dtypes:
        raise UserError(
            f"The daemon sent a {buf.width}×{buf.height} {buf.dtype} image for a "
            f"{region.width}×{region.height} region; the daemon and plug-in versions may "
            "differ: reinstall with `dhi install-gimp-plugin`."
        )
    return buf


def as_rgba_ink(buf: Buffer, mask: bytes | None) -> bytes:
    """Any 1/3/4-channel uint8 result -> R'G'B'A u8, alpha limited to the selection."""
    if buf.channels == 4:
        data = buf.data
    elif buf.channels == 1:
        data = pixels.gray_to_ink_rgba(buf.data)
    elif buf.channels == 3:
        data = pixels.rgb_to_rgba(buf.data)
    else:
        raise UserError(f"The daemon sent a {buf.channels}-channel image; expected 1, 3 or 4.")
    return data if mask is None else pixels.apply_mask(data, 4, mask)


# ---- Hatch -------------------------------------------------------------------------------


def _prefill_from_daemon(client: dhi_client.Client, config: Gimp.ProcedureConfig) -> str:
    """Copy the daemon's shared settings (what the Tk applet last set) into the dialog."""
    if not client.has("settings_get"):
        return "The daemon keeps no shared settings; using this dialog's values."
    try:
        reply = client.call("settings_get", timeout=client.connect_timeout).result
    except DaemonError as exc:
        return f"Could not read the daemon's settings ({exc.message}); using this dialog's values."
    s = reply.get("settings") or {}
    for prop, key, kind in (
        ("azimuth", "azimuth", float),
        ("elevation", "elevation", float),
        ("texture", "texture", str),
        ("seed", "seed", int),
    ):
        value = s.get(key)
        if isinstance(value, kind) or (kind is float and isinstance(value, int)):
            config.set_property(prop, kind(value))
    if s.get("variant") in {v for v, _ in VARIANTS}:
        config.set_property("variant", s["variant"])
    if not reply.get("revision"):
        return "Defaults: the DHI applet has not picked a light yet."
    return f"Light and texture as last set in the DHI applet (revision {reply['revision']})."


def _hatch_dialog(procedure, config, note: str) -> bool:
    gi.require_version("GimpUi", "3.0")
    from gi.repository import GimpUi

    GimpUi.init(HATCH)
    dialog = GimpUi.ProcedureDialog.new(procedure, config, "DHI Hatch")
    dialog.get_label("dhi-note", note, False, False)
    dialog.fill(["dhi-note", "azimuth", "elevation", "texture", "variant", "seed", "keep-lines"])
    ok = dialog.run()
    dialog.destroy()
    return bool(ok)


@guarded("Hatch")
def run_hatch(procedure, run_mode, image, drawables, config, session: Session):
    tm = Timings(HATCH)
    layer = pick_layer(image, drawables)
    region_of(image, layer)  # fail on a bad selection before any dialog
    client = session.client = connect(config.get_property("endpoint"), run_mode)
    require_op(client, "hatch", "Hatch")
    if run_mode == Gimp.RunMode.INTERACTIVE:
        note = _prefill_from_daemon(client, config)
        if not _hatch_dialog(procedure, config, note):
            return procedure.new_return_values(Gimp.PDBStatusType.CANCEL, GLib.Error())
    az = float(config.get_property("azimuth"))
    el = float(config.get_property("elevation"))
    texture = str(config.get_property("texture") or "")
    variant = str(config.get_property("variant"))
    seed = int(config.get_property("seed"))
    timeout = float(config.get_property("timeout"))
    if run_mode == Gimp.RunMode.INTERACTIVE and client.has("settings_set"):
        # Tell the applet what was chosen here, so both show the same light.
        with contextlib.suppress(DaemonError):  # sharing is a convenience
            client.call(
                "settings_set",
                {
                    "azimuth": az,
                    "elevation": el,
                    "texture": texture,
                    "variant": variant,
                    "seed": seed,
                },
                timeout=client.connect_timeout,
            )

    progress = session.progress = GimpProgress("DHI Hatch")
    progress.span(0.0, 0.05, "reading the layer")
    tm.lap("setup")
    region, image_buf, mask, read_t = read_drawing(image, layer, client)
    tm.lap("read")
    if client.has("contour_put"):
        with contextlib.suppress(DaemonError):  # the applet previews what GIMP sent
            client.call(
                "contour_put",
                {"source": "gimp", "name": layer.get_name()},
                [image_buf],
                timeout=client.connect_timeout + 10,
            )
        tm.lap("contour_put")
    progress.span(0.05, 0.95, "hatching")
    args = {
        "azimuth": az,
        "elevation": el,
        "variant": variant,
        "seed": seed,
        "keep_lines": bool(config.get_property("keep-lines")),
    }
    if texture:
        args["texture"] = texture
    reply = client.call("hatch", args, [image_buf], timeout=timeout, on_progress=progress)
    tm.lap("daemon_call")
    progress.span(0.95, 1.0, "adding the layer")
    tell_warnings("Hatch", reply.result)  # e.g. a layer that is mostly ink
    buf = result_buffer(reply, ("layer",), region)
    ink = as_rgba_ink(buf, mask)
    tm.lap("convert_out")
    name = pixels.hatch_layer_name(az, el, texture, variant, seed)
    image.undo_group_start()
    try:
        new = add_layer(image, layer, name, region, ink, pixels.FORMAT_RGBA)
        image.set_selected_layers([new])
    finally:
        image.undo_group_end()
    tm.lap("write_back")
    tm.write(
        **read_t,
        inference=float(reply.result.get("ms", 0.0)) / 1000,
        transport_kind=client.transport,
        pixels=region.pixels,
    )
    Gimp.displays_flush()
    return _success(procedure, new)


# ---- Vectorise ---------------------------------------------------------------------------


def strokes_of(result: dict[str, Any]) -> list[list[list[float]]]:
    """Polylines (pixel coordinates of the region) from the vectoriser's JSON graph."""
    strokes = result.get("strokes")
    verts, edges = result.get("vertices"), result.get("edges")
    if isinstance(strokes, list):
        out = []
        for s in strokes:
            pts = s.get("points") if isinstance(s, dict) else s
            if not isinstance(pts, list) or not pts:
                continue
            if all(isinstance(v, int) for v in pts):  # vertex indices into "vertices"
                if not isinstance(verts, list) or max(pts) >= len(verts) or min(pts) < 0:
                    raise UserError("The daemon's vectorise reply has a stroke outside its graph.")
                pts = [verts[v] for v in pts]
            out.append(pts)
        return out
    if isinstance(verts, list) and isinstance(edges, list):  # a bare graph: one stroke an edge
        return [[verts[a], verts[b]] for a, b in edges]
    raise UserError("The daemon's vectorise reply has neither strokes nor a graph.")


def add_paths(
    image: Gimp.Image,
    strokes: list[list[list[float]]],
    region: pixels.Region,
    one_path: bool,
    base: str,
    pixel_centre: float,
) -> list[Gimp.Path]:
    """GIMP paths on the canvas: one path holding every stroke, or one path per stroke."""
    dx = region.image_x + pixel_centre
    dy = region.image_y + pixel_centre
    made: list[Gimp.Path] = []
    path = None
    for i, stroke in enumerate(strokes):
        if path is None or not one_path:
            name = f"{base} ({len(strokes)} strokes)" if one_path else f"{base} stroke {i + 1}"
            path = Gimp.Path.new(image, name)
            image.insert_path(path, None, 0)
            made.append(path)
        points, closed = pixels.polyline_controlpoints(stroke, dx, dy)
        if len(points) == 6:  # a dot: GIMP needs two anchors for a visible stroke
            points += points
        path.stroke_new_from_points(Gimp.PathStrokeType.BEZIER, points, closed)
    for p in made:
        p.set_visible(True)
    return made


MASKS_LAYER = "DHI masks (red vertex, green edge, blue background)"


def add_masks_layer(image, above, region, buf: Buffer) -> Gimp.Layer:
    """The vectoriser's (background, edge, vertex) probabilities as one RGB layer."""
    if buf.dtype == "float32" and buf.channels == 3:
        rgb = pixels.reorder_channels(buf.data, 3, [2, 1, 0], itemsize=4)
        fmt = "R'G'B' float"
    elif buf.dtype == "uint8" and buf.channels in (1, 3, 4):
        rgb, fmt = as_rgba_ink(buf, None), pixels.FORMAT_RGBA
    else:
        raise UserError(f"The daemon sent masks of shape {list(buf.shape)} {buf.dtype}.")
    layer = add_layer(image, above, MASKS_LAYER, region, rgb, fmt)
    layer.set_opacity(50.0)
    return layer


def add_reconstruction_layer(image, above, region, paths, pen_width: float) -> Gimp.Layer:
    """The strokes re-drawn by GIMP itself at the drawing's pen width (Î of Eq. 3.8)."""
    layer = add_layer(
        image,
        above,
        "DHI reconstruction",
        region,
        bytes(region.width * region.height * 4),
        pixels.FORMAT_RGBA,
    )
    Gimp.context_push()
    try:
        Gimp.context_set_stroke_method(Gimp.StrokeMethod.LINE)
        Gimp.context_set_line_width(max(1.0, pen_width))
        Gimp.context_set_foreground(Gegl.Color.new("black"))
        Gimp.context_set_antialias(True)
        for path in paths:
            layer.edit_stroke_item(path)
    finally:
        Gimp.context_pop()
    return layer


@guarded("Vectorise")
def run_vectorise(procedure, run_mode, image, drawables, config, session: Session):
    tm = Timings(VECTORISE)
    layer = pick_layer(image, drawables)
    region_of(image, layer)
    client = session.client = connect(config.get_property("endpoint"), run_mode)
    require_op(client, "vectorise", "Vectorise to paths")
    if run_mode == Gimp.RunMode.INTERACTIVE and not _choose_dialog(
        procedure,
        config,
        VECTORISE,
        "DHI Vectorise to paths",
        ["one-path", "reconstruction", "masks", "beta", "tau", "lam", "i-max", "tolerance"],
    ):
        return procedure.new_return_values(Gimp.PDBStatusType.CANCEL, GLib.Error())
    want_recon = bool(config.get_property("reconstruction"))
    want_masks = bool(config.get_property("masks"))
    progress = session.progress = GimpProgress("DHI Vectorise")
    progress.span(0.0, 0.05, "reading the layer")
    tm.lap("setup")
    region, image_buf, _mask, read_t = read_drawing(image, layer, client)
    tm.lap("read")
    args = {
        "beta": float(config.get_property("beta")),
        "tau": float(config.get_property("tau")),
        "lam": float(config.get_property("lam")),
        "i_max": int(config.get_property("i-max")),
        "tolerance": float(config.get_property("tolerance")),
        "masks": want_masks,
    }
    progress.span(0.05, 0.95, "vectorising")
    reply = client.call(
        "vectorise",
        args,
        [image_buf],
        timeout=float(config.get_property("timeout")),
        on_progress=progress,
    )
    tm.lap("daemon_call")
    progress.span(0.95, 1.0, "adding paths")
    strokes = strokes_of(reply.result)
    info = reply.result.get("info") or {}
    tell_warnings("Vectorise", info)  # e.g. a photo rather than a line drawing
    image.undo_group_start()
    try:
        # Vertices use the pixel-centre convention (pixel c's centre is x = c);
        # in GIMP that centre is at c + 0.5.
        paths = add_paths(
            image,
            strokes,
            region,
            bool(config.get_property("one-path")),
            f"DHI {layer.get_name()}",
            0.5,
        )
        top = layer
        if want_masks:
            top = add_masks_layer(
                image,
                top,
                region,
                result_buffer(reply, ("masks",), region, ("float32", "uint8")),
            )
        if want_recon and paths:
            pen = float(info.get("pen_width") or 2.0)
            top = add_reconstruction_layer(image, top, region, paths, pen)
    finally:
        image.undo_group_end()
    tm.lap("write_back")
    server_ms = (info.get("timings_ms") or {}).get("total", 0.0)
    tm.write(
        **read_t,
        inference=float(server_ms) / 1000,
        transport_kind=client.transport,
        pixels=region.pixels,
        strokes=len(strokes),
    )
    Gimp.displays_flush()
    return _success(procedure, paths[0] if paths else None, len(strokes))


# ---- Send to plotter and Export: a stroke document from paths or the layer -------------------


def visible_paths(image: Gimp.Image) -> list[Gimp.Path]:
    return [p for p in image.get_paths() if p.get_visible()]


def strokes_from_paths(paths: list[Gimp.Path], precision: float = 0.25) -> list[list[list[float]]]:
    """Every stroke of the given paths as a polyline (curves flattened by GIMP), canvas px."""
    out: list[list[list[float]]] = []
    for path in paths:
        for sid in path.get_strokes():
            coords, closed = path.stroke_interpolate(sid, precision)
            pts = [[coords[i], coords[i + 1]] for i in range(0, len(coords) - 1, 2)]
            if closed and pts and pts[0] != pts[-1]:
                pts.append(list(pts[0]))
            if len(pts) >= 2:
                out.append(pts)
    return out


def stroke_document(
    image: Gimp.Image, strokes: list[list[list[float]]], name: str
) -> dict[str, Any]:
    """The plotter's stroke-document JSON, in canvas pixels (placement fits it to the box)."""
    return {
        "units": "px",
        "width": image.get_width(),
        "height": image.get_height(),
        "physical": False,
        "layers": [{"name": name, "strokes": strokes}],
    }


def document_for(
    image: Gimp.Image,
    drawables: list,
    source: str,
    client: dhi_client.Client,
    progress: GimpProgress,
    timeout: float,
) -> tuple[dict[str, Any], str]:
    """(stroke document, a description of where it came from)."""
    paths = visible_paths(image)
    if source == "paths" or (source == "auto" and paths):
        if not paths:
            raise UserError(
                "The image has no visible paths to plot. Run Filters ▸ DHI ▸ Vectorise to "
                'paths first (or draw paths), or choose the source "layer".',
                calling=True,
            )
        strokes = strokes_from_paths(paths)
        if not strokes:
            raise UserError("The visible paths hold no strokes with two or more points.")
        return stroke_document(image, strokes, paths[0].get_name()), f"{len(paths)} visible paths"
    layer = pick_layer(image, drawables)
    require_op(client, "vectorise", "plotting a layer")
    progress.span(0.0, 0.05, "reading the layer")
    region, image_buf, _mask, _t = read_drawing(image, layer, client)
    progress.span(0.05, 0.9, "vectorising")
    reply = client.call(
        "vectorise",
        {},
        [image_buf],
        timeout=timeout,
        on_progress=progress,
    )
    centre = 0.0 if reply.result.get("coordinates") == "gimp" else 0.5
    dx, dy = region.image_x + centre, region.image_y + centre
    strokes = [[[p[0] + dx, p[1] + dy] for p in s] for s in strokes_of(reply.result)]
    if not strokes:
        raise UserError(f'The vectoriser found no strokes in layer "{layer.get_name()}".')
    return stroke_document(image, strokes, layer.get_name()), f'layer "{layer.get_name()}"'


def describe_stats(summary: dict[str, Any]) -> str:
    """The plotter's statistics (after optimisation) in one line."""
    stats = summary.get("after") if isinstance(summary.get("after"), dict) else summary
    parts = []
    if isinstance(stats.get("strokes"), int):
        parts.append(f"{stats['strokes']} strokes")
    for key, label in (("pen_down_mm", "pen-down"), ("pen_up_mm", "pen-up travel")):
        if isinstance(stats.get(key), int | float):
            parts.append(f"{label} {stats[key] / 1000:.2f} m")
    if isinstance(stats.get("pen_lifts"), int):
        parts.append(f"{stats['pen_lifts']} pen lifts")
    if isinstance(stats.get("total_s"), int | float):
        m, sec = divmod(int(round(stats["total_s"])), 60)
        parts.append(f"about {m} min {sec:02d} s")
    return ", ".join(parts) or "no statistics"


def _choose_dialog(procedure, config, name: str, title: str, props: list[str]) -> bool:
    from gi.repository import GimpUi

    GimpUi.init(name)
    dialog = GimpUi.ProcedureDialog.new(procedure, config, title)
    dialog.fill(props)
    ok = dialog.run()
    dialog.destroy()
    return bool(ok)


HANDOVER_WAIT = 15.0  # s: long enough to see the plotter answer, far shorter than a plot


def hand_over_plot(client: dhi_client.Client, args: dict[str, Any], progress: GimpProgress) -> str:
    """Start `plot` and return its id once the daemon is streaming (or has queued) it.

    The daemon keeps a plot running when its client disconnects, so the plug-in waits
    only for early failures (busy port, no plotter there, bad profile), then lets go.
    """
    rid = client.send("plot", args)
    deadline = time.monotonic() + HANDOVER_WAIT

    class Streaming(Exception):
        pass

    def on_progress(event: Progress) -> None:
        progress(event)
        if event.stage.startswith("line"):
            raise Streaming

    try:
        left = deadline - time.monotonic()
        reply = client.wait(rid, "plot", timeout=max(0.5, left), on_progress=on_progress)
        return str(reply.result.get("id", rid))  # a tiny drawing may finish at once
    except Streaming:
        return rid
    except dhi_client.ReplyTimeout:
        # Still connecting to the plotter: hand over if the daemon has it on its table.
        status = client.call("plot_status", {"id": rid}, timeout=client.connect_timeout)
        plot = status.result.get("plot") or {}
        if plot.get("ended") is None:
            return rid
        raise UserError(f"The plot ended before it started: {plot.get('error') or plot}") from None


@guarded("Send to plotter")
def run_plot(procedure, run_mode, image, drawables, config, session: Session):
    client = session.client = connect(config.get_property("endpoint"), run_mode)
    require_op(client, "plot", "Send to plotter")
    if run_mode == Gimp.RunMode.INTERACTIVE and not _choose_dialog(
        procedure, config, PLOT, "DHI Send to plotter", ["source", "profile", "port"]
    ):
        return procedure.new_return_values(Gimp.PDBStatusType.CANCEL, GLib.Error())
    profile = str(config.get_property("profile") or "") or "grbl-servo"
    port = str(config.get_property("port") or "").strip()
    if not port:
        raise UserError(
            "Give the plotter's port: a serial device such as /dev/ttyUSB0 or COM3, "
            "socket://HOST:PORT, or fakegrbl:// to try it without a plotter.",
            calling=True,
        )
    timeout = float(config.get_property("timeout"))
    progress = session.progress = GimpProgress("DHI Send to plotter")
    doc, origin = document_for(
        image, drawables, str(config.get_property("source")), client, progress, timeout
    )
    args = {"drawing": doc, "profile": profile, "port": port}
    stats = "statistics unavailable"
    if client.has("export"):
        progress.span(0.9, 0.95, "planning the plot")
        summary = client.call("export", {**args, "format": "gcode"}, timeout=timeout).result
        stats = describe_stats(summary)
    if run_mode == Gimp.RunMode.INTERACTIVE and not _ask_yes_no(
        "Send this drawing to the plotter?",
        f"{origin} on {port} with profile {profile}:\n{stats}.\n\nThe daemon streams "
        "the plot; GIMP is free at once.",
    ):
        return procedure.new_return_values(Gimp.PDBStatusType.CANCEL, GLib.Error())
    progress.span(0.95, 1.0, "handing the job to the daemon")
    job = hand_over_plot(client, args, progress)
    Gimp.message(
        f"DHI: plot {job} is running on {port} ({origin}; {stats}). The daemon streams "
        f"it: follow it in the DHI applet (the daemon's plot_status, id {job})."
    )
    return _success(procedure, job, stats)


@guarded("Export")
def run_export(procedure, run_mode, image, drawables, config, session: Session):
    client = session.client = connect(config.get_property("endpoint"), run_mode)
    require_op(client, "export", "Export G-code / SVG")
    if run_mode == Gimp.RunMode.INTERACTIVE and not _choose_dialog(
        procedure,
        config,
        EXPORT,
        "DHI Export G-code / SVG",
        ["source", "format", "profile", "file"],
    ):
        return procedure.new_return_values(Gimp.PDBStatusType.CANCEL, GLib.Error())
    gfile = config.get_property("file")
    if gfile is None or not gfile.get_path():
        raise UserError("Choose a file to export to (a local .gcode or .svg path).", True)
    path = gfile.get_path()
    fmt = str(config.get_property("format"))
    progress = session.progress = GimpProgress("DHI Export")
    doc, origin = document_for(
        image,
        drawables,
        str(config.get_property("source")),
        client,
        progress,
        float(config.get_property("timeout")),
    )
    progress.span(0.9, 1.0, f"writing {fmt}")
    args = {"drawing": doc, "format": fmt}
    profile = str(config.get_property("profile") or "")
    if profile:
        args["profile"] = profile
    reply = client.call("export", args, timeout=float(config.get_property("timeout")))
    text = reply.result.get("text")
    if not isinstance(text, str) or not text:
        raise UserError("The daemon's export reply holds no text.")
    try:
        with open(path, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
    except OSError as exc:
        raise UserError(f"Cannot write {path}: {exc.strerror or exc}") from None
    stats = describe_stats(reply.result)
    if run_mode == Gimp.RunMode.INTERACTIVE:
        Gimp.message(f"DHI: wrote {path} from {origin} ({stats}).")
    return _success(procedure, stats)


def _add_source_arg(p: Gimp.Procedure) -> None:
    choice = Gimp.Choice.new()
    choice.add("auto", 0, "Visible paths, else vectorise the layer", "")
    choice.add("paths", 1, "Visible paths", "")
    choice.add("layer", 2, "Vectorise the selected layer", "")
    p.add_choice_argument("source", "_Source", "what to draw", choice, "auto", RW)


def _register_plot(p: Gimp.Procedure) -> None:
    p.set_menu_label("Send to _plotter…")
    p.set_documentation(
        "Plot the drawing on a pen plotter through the DHI daemon",
        "Turns the visible paths (or the vectorised layer) into a plot job and hands it to "
        "the daemon, which streams it to the plotter; GIMP is free at once.",
        PLOT,
    )
    _add_source_arg(p)
    p.add_string_argument(
        "profile", "_Machine profile", "e.g. grbl-servo, grbl-z", "grbl-servo", RW
    )
    p.add_string_argument("port", "_Port", "/dev/ttyUSB0, COM3, socket://host:port", "", RW)
    _add_endpoint_args(p, 120.0)
    p.add_string_return_value("job", "Job", "the daemon's plot job id", "", RW)
    p.add_string_return_value("stats", "Statistics", "strokes, lengths, time", "", RW)


def _register_export(p: Gimp.Procedure) -> None:
    p.set_menu_label("_Export G-code / SVG…")
    p.set_documentation(
        "Export the drawing as G-code or SVG for a plotter",
        "Turns the visible paths (or the vectorised layer) into G-code or SVG for a "
        "machine profile, through the DHI daemon.",
        EXPORT,
    )
    _add_source_arg(p)
    choice = Gimp.Choice.new()
    choice.add("gcode", 0, "G-code", "")
    choice.add("svg", 1, "SVG", "")
    p.add_choice_argument("format", "_Format", "G-code or SVG", choice, "gcode", RW)
    p.add_string_argument(
        "profile", "_Machine profile", "e.g. grbl-servo, dobot-svg", "grbl-servo", RW
    )
    p.add_file_argument(
        "file", "_File", "where to write", Gimp.FileChooserAction.SAVE, False, None, RW
    )
    _add_endpoint_args(p, 120.0)
    p.add_string_return_value("stats", "Statistics", "strokes, lengths, time", "", RW)


# ---- registration ------------------------------------------------------------------------


def _add_endpoint_args(p: Gimp.Procedure, timeout: float) -> None:
    p.add_string_argument(
        "endpoint",
        "Daemon _endpoint",
        "DHI daemon address; empty = $DHI_ENDPOINT, the installer's config, or "
        f"{dhi_client.DEFAULT_ENDPOINT}",
        "",
        RW,
    )
    p.add_double_argument(
        "timeout",
        "_Timeout (s)",
        "longest wait for the daemon's answer",
        1.0,
        3600.0,
        timeout,
        RW,
    )


class DhiPlugIn(Gimp.PlugIn):
    def do_set_i18n(self, _name: str) -> bool:
        return False  # no translations yet; without this GIMP looks for a locale folder

    def do_query_procedures(self) -> list[str]:
        return PROCEDURES

    def do_create_procedure(self, name: str) -> Gimp.Procedure:
        runs = {HATCH: run_hatch, VECTORISE: run_vectorise, PLOT: run_plot, EXPORT: run_export}
        p = Gimp.ImageProcedure.new(self, name, Gimp.PDBProcType.PLUGIN, runs[name], None)
        p.set_image_types("*")  # indexed images get a clear message instead of a grey item
        p.set_sensitivity_mask(Gimp.ProcedureSensitivityMask.DRAWABLE)
        p.set_attribution(AUTHOR, AUTHOR, "2026")
        if name == HATCH:
            p.set_menu_label("_Hatch…")
            p.set_documentation(
                "Add hatching and a cast shadow to a contour drawing",
                "Sends the layer (or the selection's box) to the DHI daemon's hatch model "
                "and adds the result as a new layer above it. Light and texture come from "
                "the DHI applet's shared settings.",
                name,
            )
            p.add_double_argument(
                "azimuth",
                "Light _azimuth (°)",
                "0 = right, 90 = away from the viewer, counter-clockwise seen from above",
                0.0,
                360.0,
                135.0,
                RW,
            )
            p.add_double_argument(
                "elevation",
                "Light _elevation (°)",
                "0 = horizon, 90 = overhead",
                0.0,
                90.0,
                40.0,
                RW,
            )
            p.add_string_argument(
                "texture",
                "_Texture set (empty: default)",
                "a bundled texture set name; empty = the default set",
                "",
                RW,
            )
            choice = Gimp.Choice.new()
            for i, (nick, label) in enumerate(VARIANTS):
                choice.add(nick, i, label, "")
            p.add_choice_argument(
                "variant", "Model _variant", "SP, DM or SE", choice, DEFAULT_VARIANT, RW
            )
            p.add_int_argument("seed", "_Seed", "noise seed", 0, 2**31 - 1, 0, RW)
            p.add_boolean_argument(
                "keep-lines",
                "_Keep the contour lines in the layer",
                "off = hatching and shadow only",
                False,
                RW,
            )
            _add_endpoint_args(p, 300.0)
            p.add_layer_return_value("layer", "Layer", "the new hatching layer", False, RW)
        elif name == VECTORISE:
            p.set_menu_label("_Vectorise to paths")
            p.set_documentation(
                "Trace the drawing's strokes into GIMP paths",
                "Sends the layer (or the selection's box) to the DHI vectoriser and adds "
                "its strokes as paths, with an optional reconstruction and masks layer.",
                name,
            )
            p.add_boolean_argument(
                "one-path", "_One path with many strokes", "off = one path per stroke", True, RW
            )
            p.add_boolean_argument(
                "reconstruction",
                "Add _reconstruction layer",
                "the strokes stroked by GIMP at the pen width",
                False,
                RW,
            )
            p.add_boolean_argument(
                "masks", "Add _masks layer", "the edge and vertex masks the network saw", False, RW
            )
            p.add_double_argument(
                "beta", "β (edge rectangle width, px)", "Eq. 3.5", 0.5, 20.0, 1.8, RW
            )
            p.add_double_argument(
                "tau", "τ (edge threshold)", "start threshold", 0.0, 1.0, 0.35, RW
            )
            p.add_double_argument("lam", "λ (feedback step)", "threshold step", 0.0, 1.0, 0.05, RW)
            p.add_int_argument("i-max", "Feedback _iterations", "i_max", 0, 100, 10, RW)
            p.add_double_argument(
                "tolerance",
                "Simplification _tolerance (px)",
                "0 keeps every vertex",
                0.0,
                100.0,
                0.0,
                RW,
            )
            _add_endpoint_args(p, 120.0)
            p.add_path_return_value("path", "Path", "the (first) new path", True, RW)
            p.add_int_return_value("strokes", "Strokes", "number of strokes", 0, 2**31 - 1, 0, RW)
        elif name == PLOT:
            _register_plot(p)
        elif name == EXPORT:
            _register_export(p)
        p.add_menu_path(MENU)  # after set_menu_label, which GIMP requires first
        return p


if __name__ == "__main__":
    Gimp.main(DhiPlugIn.__gtype__, sys.argv)
