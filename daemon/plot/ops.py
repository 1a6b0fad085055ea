"""Daemon operations for plotting: ``export``, ``plot``, ``plot_status``, ``plot_pause``.

``drawing`` is the vectoriser's graph JSON (pixels) or a stroke document JSON (see
docs/plotting.md).  A ``plot`` runs on a worker thread for as long as the machine draws and
streams progress events.  It survives its client disconnecting (the GIMP plug-in hands the
job over and returns at once): only ``cancel`` (from any client, by the plot's request id), a
machine error or the daemon shutting down ends it, always with the pen lifted.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from daemon.ops import Job, Result, arg_bool, arg_float, arg_int, arg_str, register
from daemon.plot.document import DocumentError
from daemon.plot.grbl import Control, GrblError, Progress, Stopped
from daemon.plot.optimise import ORDERS, OptimiseError, OptimiseOptions
from daemon.plot.placement import Placement
from daemon.plot.profiles import ProfileError, load_profile
from daemon.plot.readers import read_json
from daemon.protocol import BadInput, Cancelled

# Server.cancel's reason when the requesting client's connection drops (daemon/server.py).
DISCONNECTED = "the client disconnected"
KEEP_FINISHED = 20


@dataclass
class PlotRecord:
    id: str
    port: str
    profile: str
    total: int
    control: Control
    status: str = "starting"  # starting, running, paused, done, failed, stopped
    acked: int = 0
    state: str = ""
    eta: float | None = None
    error: str = ""
    started: float = field(default_factory=time.time)
    ended: float | None = None
    handed_over: bool = False

    def as_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "port": self.port,
            "profile": self.profile,
            "status": self.status,
            "acked": self.acked,
            "total": self.total,
            "fraction": round(self.acked / self.total, 4) if self.total else 1.0,
            "machine_state": self.state,
            "eta_s": None if self.eta is None else round(self.eta, 1),
            "error": self.error,
            "started": self.started,
            "ended": self.ended,
            "handed_over": self.handed_over,
        }


class PlotManager:
    """Daemon-wide table of plots; one plot per port at a time."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.plots: dict[str, PlotRecord] = {}

    def add(self, rec: PlotRecord) -> None:
        with self.lock:
            for other in self.plots.values():
                if other.port == rec.port and other.ended is None:
                    raise BadInput(
                        f'port {rec.port} is busy with plot "{other.id}" ({other.status}); '
                        "cancel it or wait for it to finish"
                    )
            if rec.id in self.plots and self.plots[rec.id].ended is None:
                raise BadInput(f'a plot with id "{rec.id}" is running; use a new request id')
            self.plots[rec.id] = rec
            done = sorted((p for p in self.plots.values() if p.ended), key=lambda p: p.ended or 0)
            for old in done[:-KEEP_FINISHED]:
                self.plots.pop(old.id, None)

    def get(self, pid: str) -> PlotRecord:
        with self.lock:
            rec = self.plots.get(pid)
        if rec is None:
            raise BadInput(f'no plot with id "{pid}"; plot_status without "id" lists them')
        return rec

    def all(self) -> list[PlotRecord]:
        with self.lock:
            return list(self.plots.values())


_LOCAL = PlotManager()  # in-process use (job.context is None)


def manager(job: Job) -> PlotManager:
    if job.context is None:
        return _LOCAL
    return job.context.state.setdefault("plot", PlotManager())


# ---- shared argument handling ----------------------------------------------------------------


def _prepare(job: Job, default_profile: str):
    from daemon.plot.pipeline import input_key, prepare

    args = job.args
    drawing = args.get("drawing")
    if not isinstance(drawing, dict):
        raise BadInput(
            'argument "drawing" is required: the vectoriser\'s graph JSON object '
            '{"width", "height", "vertices", "edges", "strokes"} or a stroke document '
            '{"units", "width", "height", "layers"}'
        )
    order = arg_str(args, "order", "2opt", choices=ORDERS)
    opts = OptimiseOptions(
        dedupe=arg_bool(args, "dedupe", True),
        merge_tolerance=arg_float(args, "merge", 0.05, 0.0, 10.0),
        simplify_tolerance=arg_float(args, "simplify", 0.02, 0.0, 10.0),
        order=order,
        reverse=arg_bool(args, "reverse", True),
        min_gap=arg_float(args, "min_gap", 0.2, 0.0, 10.0),
    )
    if not arg_bool(args, "optimise", True):
        opts = OptimiseOptions(False, 0.01, 0.0, 0.0, "none", True, 0.0)
    margin = args.get("margin")
    how = Placement(
        scale=arg_float(args, "scale", 1.0, 1e-6, 1e6),
        fit=arg_bool(args, "fit", False),
        margin=None if margin is None else arg_float(args, "margin", lo=0.0, hi=1e4),
    )
    try:
        profile = load_profile(arg_str(args, "profile", default_profile, max_len=256))
        doc = read_json(drawing, "drawing")
        prepared = prepare(doc, profile, how, opts)
    except (DocumentError, ProfileError, OptimiseError) as exc:
        raise BadInput(str(exc)) from None
    prepared.input_key = input_key(json.dumps(drawing, sort_keys=True).encode(), profile, how, opts)
    return prepared


# ---- export ----------------------------------------------------------------------------------


@register("export", 'G-code or SVG for a drawing: {"drawing", "profile", "format"?, "fit"?, ...}')
def export(job: Job) -> Result:
    job.progress(0.0, "optimising")
    prepared = _prepare(job, "grbl-servo")
    fmt = arg_str(job.args, "format", prepared.profile.format, choices=("gcode", "svg"))
    job.progress(0.8, "writing")
    if fmt == "gcode":
        try:
            program = prepared.program()
        except ProfileError as exc:
            raise BadInput(str(exc)) from None
        text, lines = program.text(), len(program.lines)
    else:
        text = prepared.svg()
        lines = text.count("\n")
    return Result({"format": fmt, "text": text, "lines": lines, **prepared.summary()})


# ---- plot ------------------------------------------------------------------------------------


@register("plot", 'stream a drawing to a GRBL plotter: {"drawing", "port", "profile", ...}')
def plot(job: Job) -> Result:
    from daemon.plot.plotjob import PlotOptions, plot_program

    port = arg_str(job.args, "port", max_len=512)
    job.progress(0.0, "optimising")
    prepared = _prepare(job, "grbl-servo")
    if prepared.profile.format != "gcode":
        raise BadInput(f"profile {prepared.profile.name!r} writes SVG; plot needs a G-code profile")
    program = prepared.program()
    opts = PlotOptions(
        port=port,
        baud=arg_int(job.args, "baud", 115200, 1200, 4_000_000),
        mode=arg_str(job.args, "mode", "count", choices=("count", "response")),
        rx_buffer=arg_int(job.args, "rx_buffer", 128, 90, 1 << 20),
        resume=arg_bool(job.args, "resume", False),
        unlock=arg_bool(job.args, "unlock", False),
        banner_timeout=arg_float(job.args, "banner_timeout", 10.0, 0.1, 120.0),
    )
    control = Control()
    rec = PlotRecord(job.id, port, prepared.profile.name, len(program.lines), control)
    manager(job).add(rec)

    def watch_cancel() -> None:
        # Cancel requests and daemon shutdown become a safe stop; a dropped client does not.
        if not job.cancelled:
            return
        if job.cancel_reason == DISCONNECTED:
            rec.handed_over = True
        elif not control.want_stop:
            control.stop(job.cancel_reason)

    def on_progress(p: Progress) -> None:
        rec.acked, rec.state, rec.eta = p.acked, p.state, p.eta
        rec.status = "paused" if control.want_pause else "running"
        watch_cancel()
        if not job.cancelled:
            try:
                job.progress(p.fraction, f"line {p.acked}/{p.total} {p.state}")
            except Cancelled:
                watch_cancel()

    def on_connected(_streamer: Any) -> None:
        rec.status = "running"

    try:
        result = plot_program(
            program, opts, control, on_progress, "drawing", on_connected, prepared.input_key
        )
    except Stopped as exc:
        rec.status, rec.error, rec.ended = "stopped", str(exc), time.time()
        raise Cancelled(f"plot stopped safely at line {rec.acked}: {exc}") from None
    except GrblError as exc:
        rec.status, rec.error, rec.ended = "failed", str(exc), time.time()
        raise BadInput(str(exc)) from None
    except BaseException as exc:
        rec.status, rec.error, rec.ended = "failed", f"{type(exc).__name__}: {exc}", time.time()
        raise
    rec.status, rec.acked, rec.ended = "done", result.acked, time.time()
    job.progress(1.0, "done") if not job.cancelled else None
    return Result(
        {
            "id": job.id,
            "status": "done",
            "acked": result.acked,
            "total": result.total,
            "elapsed_s": round(result.elapsed, 3),
            **prepared.summary(),
        }
    )


@register("plot_status", 'state of plots: {"id"?} (all recent plots without it)', inline=True)
def plot_status(job: Job) -> Result:
    mgr = manager(job)
    if "id" in job.args:
        return Result({"plot": mgr.get(arg_str(job.args, "id", max_len=128)).as_json()})
    return Result({"plots": [p.as_json() for p in mgr.all()]})


@register("plot_pause", 'pause or resume a plot: {"id", "pause": true|false}', inline=True)
def plot_pause(job: Job) -> Result:
    rec = manager(job).get(arg_str(job.args, "id", max_len=128))
    if rec.ended is not None:
        raise BadInput(f'plot "{rec.id}" has ended ({rec.status})')
    if arg_bool(job.args, "pause", True):
        rec.control.pause()
        rec.status = "paused"
    else:
        rec.control.resume()
        rec.status = "running"
    return Result({"plot": rec.as_json()})
