"""One plot job: a program streamed to a port, with its journal, resume and safe ending."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass

from daemon.plot.gcode import LineState, Program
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


def _program_path(port: str):
    return journal_path(port).with_suffix(".program.json")


def save_program(program: Program, port: str) -> None:
    """Keep the exact program next to the journal: resume must not depend on re-optimising."""
    path = _program_path(port)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {
        "sha256": program.sha256,
        "profile": program.profile.name,
        "lines": program.lines,
        "states": [[round(s.x, 4), round(s.y, 4), int(s.pen_down)] for s in program.states],
    }
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data), encoding="utf-8")
    os.replace(tmp, path)


def resume_point(program: Program, port: str, input_key: str) -> tuple[Program, int]:
    """The stored program of the interrupted plot and the line to continue at."""
    path = journal_path(port)
    state = Journal.load(path)
    if state is None:
        raise ResumeError(f"nothing to resume on {port}: no journal at {path}")
    if state.status == "done":
        raise ResumeError(f"the last plot on {port} finished; nothing to resume")
    if state.meta.get("input_key") != input_key:
        raise ResumeError(
            f"the interrupted plot on {port} was a different program "
            f"({state.meta.get('source', '?')}, profile {state.meta.get('profile', '?')}); "
            "use the same input, profile and options, or plot again without --resume"
        )
    try:
        data = json.loads(_program_path(port).read_text(encoding="utf-8"))
        stored = Program(
            list(data["lines"]),
            [LineState(float(x), float(y), bool(p)) for x, y, p in data["states"]],
            program.profile,
        )
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ResumeError(f"the saved program for {port} is unreadable ({exc})") from None
    if stored.sha256 != state.meta.get("sha256"):
        raise ResumeError(f"the saved program for {port} does not match its journal")
    return stored, state.acked


def plot_program(
    program: Program,
    opts: PlotOptions,
    control: Control | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    source: str = "",
    on_connected: Callable[[GrblStreamer], None] | None = None,
    input_key: str | None = None,
) -> StreamResult:
    """Stream ``program``; ``input_key`` names what it was made from (drawing + profile +
    options), so ``resume`` finds the interrupted job even if optimising again would differ."""
    input_key = input_key or program.sha256
    start = 0
    if opts.resume:
        program, start = resume_point(program, opts.port, input_key)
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
        if not opts.resume:
            save_program(program, opts.port)
        journal.begin(
            {
                "sha256": program.sha256,
                "input_key": input_key,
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
