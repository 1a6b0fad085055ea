"""Checks run INSIDE real GIMP 3 (python-fu-eval batch), against a real daemon on loopback.

Fed to `gimp-console-3.0 ... --batch-interpreter=python-fu-eval -b - --quit` by
tests/gimp/test_gimp_real.py (through gimp_plugin/headless.py). Environment:
DHI_WORK (a folder holding drawing.png, as GIMP sees it), DHI_ENDPOINT (the daemon),
DHI_DEAD_ENDPOINT (a port nobody listens on), DHI_CHECKS (comma-separated features
whose daemon operations are available: hatch, vectorise, plot, export).

Prints one line per check ("PASS name" / "FAIL name: why"), "DATA key value" lines the
test reads, and finally "RESULT: N passed, N failed".
"""

import os
import random
import time
import traceback

import gi

gi.require_version("Gimp", "3.0")
gi.require_version("Gegl", "0.4")
from gi.repository import Gegl, Gimp, Gio  # noqa: E402

WORK = os.environ["DHI_WORK"]
ENDPOINT = os.environ["DHI_ENDPOINT"]
DEAD = os.environ["DHI_DEAD_ENDPOINT"]
CHECKS = set(filter(None, os.environ.get("DHI_CHECKS", "").split(",")))
PROCS = ["dhi-hatch", "dhi-vectorise", "dhi-send-to-plotter", "dhi-export"]
OFFSET = (20, 10)
passed = 0
failed = 0


def check(name, ok, why=""):
    global passed, failed
    if ok:
        passed += 1
        print(f"PASS {name}", flush=True)
    else:
        failed += 1
        print(f"FAIL {name}: {why}", flush=True)


def data(key, value):
    print(f"DATA {key} {value}", flush=True)


def run(proc_name, image, drawables, **props):
    """Run a DHI procedure non-interactively -> (status, values list, error message)."""
    proc = Gimp.get_pdb().lookup_procedure(proc_name)
    cfg = proc.create_config()
    cfg.set_property("run-mode", Gimp.RunMode.NONINTERACTIVE)
    cfg.set_property("image", image)
    cfg.set_core_object_array("drawables", drawables)
    for key, value in props.items():
        cfg.set_property(key.replace("_", "-"), value)
    res = proc.run(cfg)
    status = res.index(0)
    values = [res.index(i) for i in range(1, res.length())]
    message = values[0] if status != Gimp.PDBStatusType.SUCCESS and values else ""
    return status, values, str(message or "")


def succeeds_on_scratch(proc: str, image, layer, label: str) -> None:  # noqa: ANN001
    """Run ``proc`` on a throwaway image's layer, check it succeeded, and drop the image."""
    st, _, msg = run(proc, image, [layer])
    check(f"{proc} on a {label} succeeds", st == Gimp.PDBStatusType.SUCCESS, msg)
    image.delete()


def read_text(path):
    with open(path, encoding="utf-8") as fh:
        return fh.read()


def alpha_ink(layer):
    """Share of the layer's pixels with visible ink (alpha > 32)."""
    w, h = layer.get_width(), layer.get_height()
    raw = bytes(
        layer.get_buffer().get(Gegl.Rectangle.new(0, 0, w, h), 1.0, "Y'A u8", Gegl.AbyssPolicy.NONE)
    )
    alpha = raw[1::2]
    dark = alpha.translate(bytes(1 if v > 32 else 0 for v in range(256))).count(1)
    return dark / max(1, len(alpha))


def load_drawing():
    image = Gimp.file_load(
        Gimp.RunMode.NONINTERACTIVE, Gio.File.new_for_path(f"{WORK}/drawing.png")
    )
    if image.get_base_type() != Gimp.ImageBaseType.RGB:
        image.convert_rgb()  # the main run is RGBA; a 16-bit grey copy is checked later
    layer = image.get_layers()[0]
    if not layer.has_alpha():
        layer.add_alpha()
    w, h = layer.get_width(), layer.get_height()
    # A bigger canvas shifts the layer: the plug-in must honour layer offsets.
    image.resize(w + 2 * OFFSET[0], h + 2 * OFFSET[1], OFFSET[0], OFFSET[1])
    return image, layer


def main():
    pdb = Gimp.get_pdb()
    for name in PROCS:  # a plug-in that raised at query time is silently missing
        check(f"procedure {name} is registered", pdb.procedure_exists(name))

    image, layer = load_drawing()
    _, ox, oy = layer.get_offsets()
    check("sample drawing loaded with offsets", (ox, oy) == OFFSET, f"offsets {(ox, oy)}")
    w, h = layer.get_width(), layer.get_height()

    # ---- bad input: each gets a message saying what to do, none hangs ----------------------
    st, _, msg = run("dhi-hatch", image, [])
    check(
        "no layer selected is refused",
        st == Gimp.PDBStatusType.CALLING_ERROR and "one layer" in msg,
        msg,
    )
    second = Gimp.Layer.new(
        image, "second", 10, 10, Gimp.ImageType.RGBA_IMAGE, 100.0, Gimp.LayerMode.NORMAL
    )
    image.insert_layer(second, None, 0)
    st, _, msg = run("dhi-vectorise", image, [layer, second])
    check("two layers selected are refused", "2 layers are selected" in msg, msg)
    image.remove_layer(second)

    image.select_rectangle(Gimp.ChannelOps.REPLACE, 0, 0, OFFSET[0] - 5, OFFSET[1] - 5)
    st, _, msg = run("dhi-hatch", image, [layer])
    check("selection outside the layer is refused", "does not touch" in msg, msg)
    Gimp.Selection.none(image)

    indexed = Gimp.Image.new(32, 32, Gimp.ImageBaseType.RGB)
    il = Gimp.Layer.new(
        indexed, "ix", 32, 32, Gimp.ImageType.RGB_IMAGE, 100.0, Gimp.LayerMode.NORMAL
    )
    indexed.insert_layer(il, None, 0)
    indexed.convert_indexed(
        Gimp.ConvertDitherType.NONE, Gimp.ConvertPaletteType.GENERATE, 16, False, False, ""
    )
    st, _, msg = run("dhi-hatch", indexed, [indexed.get_layers()[0]])
    check("indexed image is refused with the fix", "indexed" in msg and "Image ▸ Mode" in msg, msg)
    indexed.delete()

    huge = Gimp.Image.new(30000, 30000, Gimp.ImageBaseType.GRAY)
    hl = Gimp.Layer.new(
        huge, "huge", 30000, 30000, Gimp.ImageType.GRAY_IMAGE, 100.0, Gimp.LayerMode.NORMAL
    )
    huge.insert_layer(hl, None, 0)
    t0 = time.monotonic()
    st, _, msg = run("dhi-vectorise", huge, [hl])
    check(
        "30000x30000 layer is refused before reading it",
        "30000×30000" in msg and "Scale Image" in msg,
        msg,
    )
    check(
        "huge layer answered quickly", time.monotonic() - t0 < 20, f"{time.monotonic() - t0:.1f} s"
    )
    huge.delete()

    t0 = time.monotonic()
    st, _, msg = run("dhi-hatch", image, [layer], endpoint=DEAD)
    check("daemon down names the command", f"dhi serve --bind {DEAD}" in msg, msg)
    check(
        "daemon down answers within seconds",
        time.monotonic() - t0 < 15,
        f"{time.monotonic() - t0:.1f} s",
    )

    # ---- hatch ---------------------------------------------------------------------------
    if "hatch" in CHECKS:
        before = len(image.get_layers())
        t0 = time.monotonic()
        st, vals, msg = run("dhi-hatch", image, [layer], azimuth=135.0, elevation=40.0, seed=0)
        data("hatch_seconds", round(time.monotonic() - t0, 3))
        check("hatch succeeds", st == Gimp.PDBStatusType.SUCCESS, msg)
        if st == Gimp.PDBStatusType.SUCCESS:
            new = vals[0]
            layers = image.get_layers()
            check("hatch adds one layer", len(layers) == before + 1, f"{len(layers)} layers")
            check(
                "hatch layer name",
                new.get_name().startswith("Hatching (az 135°, el 40°, texture"),
                new.get_name(),
            )
            check(
                "hatch layer above the source",
                image.get_item_position(new) + 1 == image.get_item_position(layer),
            )
            check(
                "hatch layer size",
                (new.get_width(), new.get_height()) == (w, h),
                f"{new.get_width()}x{new.get_height()}",
            )
            _, nx, ny = new.get_offsets()
            check("hatch layer offsets", (nx, ny) == OFFSET, f"{(nx, ny)}")
            ink = alpha_ink(new)
            data("hatch_ink", round(ink, 4))
            check("hatch layer has non-trivial ink", 0.002 < ink < 0.9, f"ink fraction {ink:.4f}")
            Gimp.file_save(
                Gimp.RunMode.NONINTERACTIVE,
                image,
                Gio.File.new_for_path(f"{WORK}/hatched.png"),
                None,
            )
            # selection: the result covers the selection's box, at its place on the canvas
            sx, sy, sw, sh = OFFSET[0] + w // 4, OFFSET[1] + h // 4, w // 2, h // 3
            image.select_rectangle(Gimp.ChannelOps.REPLACE, sx, sy, sw, sh)
            st, vals, msg = run("dhi-hatch", image, [layer], azimuth=300.0, elevation=20.0)
            Gimp.Selection.none(image)
            check("hatch on a selection succeeds", st == Gimp.PDBStatusType.SUCCESS, msg)
            if st == Gimp.PDBStatusType.SUCCESS:
                sel = vals[0]
                _, qx, qy = sel.get_offsets()
                got = (qx, qy, sel.get_width(), sel.get_height())
                check(
                    "selection result covers the selection box", got == (sx, sy, sw, sh), f"{got}"
                )
                image.remove_layer(sel)
            image.remove_layer(new)
        # higher precision and grey: a 16-bit linear grey copy of the drawing
        grey = image.duplicate()
        grey.convert_grayscale()
        grey.convert_precision(Gimp.Precision.U16_LINEAR)
        gl = [x for x in grey.get_layers() if x.get_name() == layer.get_name()][0]
        st, vals, msg = run("dhi-hatch", grey, [gl])
        check("hatch on a 16-bit grey layer", st == Gimp.PDBStatusType.SUCCESS, msg)
        if st == Gimp.PDBStatusType.SUCCESS:
            g = vals[0]
            check(
                "16-bit result layer is grey with alpha",
                g.type() == Gimp.ImageType.GRAYA_IMAGE,
                str(g.type()),
            )
            check("16-bit result has ink", alpha_ink(g) > 0.002)
        grey.delete()
        # Light lines on a dark page: it hatches, and the daemon's warning (invert the layer)
        # reaches the user through Gimp.message (the console's stderr, read by the test).
        dark = image.duplicate()
        dl = [x for x in dark.get_layers() if x.get_name() == layer.get_name()][0]
        dl.invert(False)
        succeeds_on_scratch("dhi-hatch", dark, dl, "hatch on an inverted layer (with a warning)")

    # ---- vectorise -----------------------------------------------------------------------
    if "vectorise" in CHECKS:
        paths_before = len(image.get_paths())
        t0 = time.monotonic()
        st, vals, msg = run("dhi-vectorise", image, [layer])
        data("vectorise_seconds", round(time.monotonic() - t0, 3))
        check("vectorise succeeds", st == Gimp.PDBStatusType.SUCCESS, msg)
        if st == Gimp.PDBStatusType.SUCCESS:
            path, n = vals[0], vals[1]
            data("vectorise_strokes", n)
            check("vectorise finds strokes", n > 0, f"{n} strokes")
            check("one path added", len(image.get_paths()) == paths_before + 1)
            check(
                "path holds every stroke",
                len(path.get_strokes()) == n,
                f"{len(path.get_strokes())} vs {n}",
            )
            xs, ys = [], []
            for sid in path.get_strokes():
                _, pts, _ = path.stroke_get_points(sid)
                xs += pts[0::2]
                ys += pts[1::2]
            inside = min(xs) >= OFFSET[0] - 1 and max(xs) <= OFFSET[0] + w + 1
            inside = inside and min(ys) >= OFFSET[1] - 1 and max(ys) <= OFFSET[1] + h + 1
            check(
                "path lies on the layer (offsets applied)",
                inside,
                f"x {min(xs):.1f}..{max(xs):.1f} y {min(ys):.1f}..{max(ys):.1f}",
            )
            # 32-bit float linear RGB goes through babl; same drawing, same strokes
            flt = image.duplicate()
            flt.convert_precision(Gimp.Precision.FLOAT_LINEAR)
            fl = [x for x in flt.get_layers() if x.get_name() == layer.get_name()][0]
            st, fvals, msg = run("dhi-vectorise", flt, [fl])
            ok = st == Gimp.PDBStatusType.SUCCESS and fvals[1] == n
            check("vectorise on a 32-bit float layer", ok, msg or f"{fvals[1]} vs {n} strokes")
            flt.delete()
            # A photo-like layer still vectorises, and the daemon's warning reaches the user
            # (Gimp.message: the console's stderr here, which the test reads).
            rng = random.Random(1)
            photo = Gimp.Image.new(96, 96, Gimp.ImageBaseType.GRAY)
            pl = Gimp.Layer.new(
                photo, "photo", 96, 96, Gimp.ImageType.GRAY_IMAGE, 100.0, Gimp.LayerMode.NORMAL
            )
            photo.insert_layer(pl, None, 0)
            noise = bytes(int(255 * rng.random() ** 0.5) for _ in range(96 * 96))
            pbuf = pl.get_buffer()
            pbuf.set(Gegl.Rectangle.new(0, 0, 96, 96), "Y' u8", noise)
            pbuf.flush()
            succeeds_on_scratch("dhi-vectorise", photo, pl, "photo-like layer (with a warning)")
            layers_before = len(image.get_layers())
            st, vals, msg = run(
                "dhi-vectorise", image, [layer], one_path=False, reconstruction=True, masks=True
            )
            check("vectorise per stroke with layers", st == Gimp.PDBStatusType.SUCCESS, msg)
            if st == Gimp.PDBStatusType.SUCCESS:
                check(
                    "one path per stroke",
                    len(image.get_paths()) == paths_before + 1 + vals[1],
                    f"{len(image.get_paths())}",
                )
                check(
                    "reconstruction and masks layers added",
                    len(image.get_layers()) == layers_before + 2,
                )
                for p in image.get_paths()[: vals[1]]:
                    image.remove_path(p)
                for lyr in image.get_layers():
                    if lyr.get_name().startswith("DHI "):
                        image.remove_layer(lyr)

    # ---- export and plot (from the paths just made) ---------------------------------------
    if "export" in CHECKS and image.get_paths():
        out = f"{WORK}/drawing.gcode"
        st, vals, msg = run(
            "dhi-export",
            image,
            [layer],
            source="paths",
            format="gcode",
            file=Gio.File.new_for_path(out),
        )
        check("export G-code succeeds", st == Gimp.PDBStatusType.SUCCESS, msg)
        if st == Gimp.PDBStatusType.SUCCESS:
            text = read_text(out)
            check("G-code file has moves", "G1" in text or "G01" in text, text[:200])
            data("export_stats", vals[0])
        out = f"{WORK}/drawing.svg"
        st, vals, msg = run(
            "dhi-export",
            image,
            [layer],
            source="paths",
            format="svg",
            file=Gio.File.new_for_path(out),
        )
        check(
            "export SVG succeeds",
            st == Gimp.PDBStatusType.SUCCESS and "<svg" in read_text(out),
            msg,
        )
    if "plot" in CHECKS and image.get_paths():
        st, vals, msg = run("dhi-send-to-plotter", image, [layer], source="paths", port="")
        check("plot without a port is refused", "port" in msg, msg)
        t0 = time.monotonic()
        st, vals, msg = run(
            "dhi-send-to-plotter", image, [layer], source="paths", port="fakegrbl://?speed=50"
        )
        took = time.monotonic() - t0
        check("send to plotter hands the job over", st == Gimp.PDBStatusType.SUCCESS, msg)
        check("send to plotter returns at once", took < 20, f"{took:.1f} s")
        if st == Gimp.PDBStatusType.SUCCESS:
            data("plot_job", vals[0])


try:
    main()
except Exception:  # noqa: BLE001 - report, never hang the batch
    failed += 1
    print("FAIL batch script raised:\n" + traceback.format_exc(), flush=True)
print(f"RESULT: {passed} passed, {failed} failed", flush=True)
