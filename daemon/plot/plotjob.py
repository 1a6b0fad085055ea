"""One plot job: a program streamed to a port, with its journal, resume and safe ending."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from daemon.plot.gcode import Program
from daemon.plot.grbl import (
    Control,
    GrblError,
    GrblStreamer,
    Job,
    Progress,
    Stopped,
    StreamResult,
    open_port,
)
from daemon.plot.journal import Journal, journal_path


class ResumeError(GrblError):
    pass


@dataclass
class PlotOptions:
    port: str
    baud: int = 115200
    mode: str = "count"  # or "response"
    rx_buffer: int = 128
    margin: int = 3
    resume: bool = False
    unlock: bool = False
    banner_timeout: float = 10.0


def resume_point(program: Program, port: str) -> int:
    """The program line to continue at, from the port's journal; checks it is the same job."""
    path = journal_path(port)
    state = Journal.load(path)
    if state is None:
        raise ResumeError(f"nothing to resume on {port}: no journal at {path}")
    if state.status == "done":
        raise ResumeError(f"the last plot on {port} finished; nothing to resume")
    if state.meta.get("sha256") != program.sha256:
        raise ResumeError(
            f"the interrupted plot on {port} was a different program "
            f"({state.meta.get('source', '?')}, profile {state.meta.get('profile', '?')}); "
            "use the same input, profile and options, or plot again without --resume"
        )
    return state.acked


def plot_program(
    program: Program,
    opts: PlotOptions,
    control: Control | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    source: str = "",
    on_connected: Callable[[GrblStreamer], None] | None = None,
) -> StreamResult:
    start = resume_point(program, opts.port) if opts.resume else 0
    p = program.profile
    restore = p.render("modal") + p.render("pen_up")
    journal = Journal(journal_path(opts.port))
    job = Job(
        lines=program.lines,
        start=start,
        prelude=program.resume_prelude(start),
        restore=restore,
        line_cost=program.line_costs(),
        journal=journal,
    )
    port = open_port(opts.port, opts.baud)
    try:
        streamer = GrblStreamer(
            port, opts.mode, opts.rx_buffer, opts.margin, banner_timeout=opts.banner_timeout
        )
        streamer.connect(unlock=opts.unlock)
        if on_connected is not None:
            on_connected(streamer)
        journal.begin(
            {
                "sha256": program.sha256,
                "total": len(program.lines),
                "source": source,
                "profile": p.name,
                "port": opts.port,
            },
            acked=start,
        )
        try:
            result = streamer.stream(job, control, on_progress)
        except Stopped as exc:
            journal.end("stopped", reason=str(exc))
            raise
        except GrblError as exc:
            journal.end("failed", error=str(exc))
            raise
        except BaseException as exc:  # KeyboardInterrupt, daemon shutdown: still resumable
            journal.end("stopped", reason=type(exc).__name__)
            raise
        journal.end("done", acked=result.acked)
        return result
    finally:
        port.close()
