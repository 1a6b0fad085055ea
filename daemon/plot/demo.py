"""`make demo` step: the bundled house drawing -> G-code, SVG, a stroke-order preview, and a
plot streamed to the GRBL emulator."""

from __future__ import annotations

from pathlib import Path

from daemon.demo import SAMPLES
from daemon.plot.fakegrbl import FakeGrbl
from daemon.plot.pipeline import prepare
from daemon.plot.plotjob import PlotOptions, plot_program
from daemon.plot.preview import render_preview
from daemon.plot.profiles import load_profile
from daemon.plot.readers import read_path


def demo(out: Path) -> list[Path]:
    out = out / "plot"
    out.mkdir(parents=True, exist_ok=True)
    doc = read_path(SAMPLES / "plot" / "house.graph.json")
    written: list[Path] = []
    for name in ("seed-cnc", "grbl-servo"):
        prepared = prepare(doc, load_profile(name))
        path = out / f"house_{name}.gcode"
        path.write_text(prepared.program().text(), encoding="utf-8")
        written.append(path)
        print(f"   {name}: before {prepared.before.table()}")
        print(f"   {name}: after  {prepared.after.table()}")
    svg = prepare(doc, load_profile("dobot-svg"))
    written.append(out / "house_dobot.svg")
    written[-1].write_text(svg.svg(), encoding="utf-8")
    written.append(render_preview(svg.placed, svg.profile, out / "house_order.png", svg.home))
    # Stream the seed profile's program through the emulator, as fast as it goes.
    prepared = prepare(doc, load_profile("seed-cnc"))
    program = prepared.program()
    import os
    import tempfile

    with tempfile.TemporaryDirectory() as state, FakeGrbl(speed=0) as emu:
        old = os.environ.get("DHI_STATE_DIR")
        os.environ["DHI_STATE_DIR"] = state
        try:
            result = plot_program(program, PlotOptions(port=emu.path), source="house")
        finally:
            if old is None:
                os.environ.pop("DHI_STATE_DIR", None)
            else:
                os.environ["DHI_STATE_DIR"] = old
    log = out / "house_stream.txt"
    log.write_text(
        f"streamed {result.acked}/{result.total} lines, {result.bytes_sent} bytes in "
        f"{result.elapsed:.2f} s to the GRBL emulator; RX buffer peak {emu.max_rx_fill}/128 "
        f"bytes, overflow bytes {emu.overflow_bytes}\n",
        encoding="utf-8",
    )
    written.append(log)
    return written
