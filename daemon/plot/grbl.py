"""Streaming G-code to a GRBL 1.1 controller over pyserial.

* **Character counting** (default): GRBL acknowledges each line with ``ok``/``error:N`` once it
  has left its 128-byte receive buffer, so the sender keeps the bytes of unacknowledged lines
  at or below ``rx_buffer - margin`` and the buffer never overflows.  **Send-response** sends
  one line at a time; it is used for settings (``$`` lines) and is the fallback for controllers
  with very small buffers.
* **Start-up**: wait for the ``Grbl 1.1`` banner (a USB Arduino resets when the port opens); if
  none comes, one soft reset asks for it; no banner at all times out with a message.  A
  machine in alarm is reported, and unlocked (``$X``) only when the caller asks.
* **Status**: ``?`` at most 5 Hz, re-armed when a report goes unanswered.
* **Pause/resume/stop**: ``!`` / ``~``; a safe stop is feed hold, wait for ``Hold:0``, soft reset
  (0x18, which empties GRBL's buffers without an alarm because motion has stopped), restore the
  modal state and lift the pen.
* **Errors**: ``error:N`` and ``ALARM:N`` stop the job and name the line, its text and the
  meaning; the pen is lifted on the way out.
* The journal records every acknowledged line, so ``resume`` continues at the exact line.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from daemon.plot.grbl_codes import alarm_meaning, error_meaning
from daemon.plot.journal import Journal

log = logging.getLogger("dhi.plot.grbl")

RX_BUFFER = 128
SAFETY_MARGIN = 3
POLL_HZ = 5.0
_BANNER = re.compile(r"^Grbl (\d+\.\d+)(\w*)")
_EEPROM = re.compile(r"^(\$\d+=|\$N|\$RST|\$I=|G10|G28\.1|G30\.1)", re.IGNORECASE)


class GrblError(Exception):
    """Something stopped a plot; ``str()`` is the message for the user."""


class PortError(GrblError):
    pass


class BannerTimeout(GrblError):
    pass


class MachineAlarm(GrblError):
    def __init__(self, code: int, message: str, line: int | None = None) -> None:
        super().__init__(message)
        self.code, self.line = code, line


class LineError(GrblError):
    def __init__(self, code: int, line: int, text: str) -> None:
        self.code, self.line, self.text = code, line, text
        super().__init__(
            f"GRBL rejected line {line} {text!r} with error:{code}: {error_meaning(code)}"
        )


class Stopped(GrblError):
    pass


# ---- ports ----------------------------------------------------------------------------------


@dataclass
class Port:
    serial: Any
    url: str
    emulator: Any = None  # the FakeGrbl behind a fakegrbl:// URL

    def close(self) -> None:
        try:
            self.serial.close()
        finally:
            if self.emulator is not None:
                self.emulator.stop()


def open_port(url: str, baud: int = 115200) -> Port:
    """Open a device path, ``socket://host:port``, or ``fakegrbl://?...`` (an emulator)."""
    import serial

    emulator = None
    target = url
    if url.startswith("fakegrbl:"):
        from daemon.plot import fakegrbl

        emulator = fakegrbl.from_url(url)
        target = emulator.path
    elif "://" not in url and not os.path.exists(url):
        raise PortError(
            f"no serial port at {url}; plug the plotter in, or list ports with "
            "`python -m serial.tools.list_ports` (for a network controller use socket://HOST:PORT)"
        )
    try:
        kwargs: dict[str, Any] = {"timeout": 0.01, "write_timeout": 5}
        if "://" not in target:
            kwargs["exclusive"] = True  # a second sender on the same port is refused, not mixed
        ser = serial.serial_for_url(target, baud, **kwargs)
    except serial.SerialException as exc:
        if emulator is not None:
            emulator.stop()
        text = str(exc)
        if "exclusively lock" in text or getattr(exc, "errno", None) in (errno.EBUSY, errno.EAGAIN):
            raise PortError(
                f"port {url} is busy: another program (a G-code sender, a serial monitor or "
                "another `dhi plot`) has it open; close it and retry"
            ) from None
        if "Permission denied" in text:
            raise PortError(
                f"no permission to open {url}; add yourself to the 'dialout' group "
                "(sudo usermod -aG dialout $USER) and log in again"
            ) from None
        raise PortError(f"cannot open {url}: {text}") from None
    except (ValueError, OSError) as exc:
        if emulator is not None:
            emulator.stop()
        raise PortError(f"cannot open {url}: {exc}") from None
    return Port(ser, url, emulator)


# ---- progress and control -------------------------------------------------------------------


@dataclass
class Progress:
    acked: int  # program lines acknowledged
    total: int
    state: str  # GRBL's state from the last status report ("Run", "Hold:0", ...)
    elapsed: float
    eta: float | None  # seconds left, from the estimated time per line
    mpos: tuple[float, ...] = ()

    @property
    def fraction(self) -> float:
        return self.acked / self.total if self.total else 1.0


class Control:
    """Thread-safe requests from the UI, the daemon or a signal handler to a running stream."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.want_pause = False
        self.want_stop = False
        self.stop_reason = "stopped by request"

    def pause(self) -> None:
        with self._lock:
            self.want_pause = True

    def resume(self) -> None:
        with self._lock:
            self.want_pause = False

    def stop(self, reason: str = "stopped by request") -> None:
        with self._lock:
            self.want_stop, self.stop_reason = True, reason


@dataclass
class Job:
    """What to stream: program lines, where to start, and how to get the machine there."""

    lines: Sequence[str]
    start: int = 0
    prelude: Sequence[str] = ()  # sent first (resume: modal state, pen up, travel, pen down)
    restore: Sequence[str] = ()  # sent after a stop/error: modal state + pen up
    line_cost: Sequence[float] = ()  # estimated seconds per line, for the ETA
    journal: Journal | None = None


@dataclass
class StreamResult:
    acked: int
    total: int
    elapsed: float
    bytes_sent: int
    status: str = "done"
    messages: list[str] = field(default_factory=list)


# ---- the streamer ---------------------------------------------------------------------------


class GrblStreamer:
    def __init__(
        self,
        port: Port,
        mode: str = "count",
        rx_buffer: int = RX_BUFFER,
        margin: int = SAFETY_MARGIN,
        poll_hz: float = POLL_HZ,
        banner_timeout: float = 10.0,
    ) -> None:
        if mode not in ("count", "response"):
            raise ValueError(f"mode must be 'count' or 'response', got {mode!r}")
        if rx_buffer - margin < 82:
            raise GrblError(
                f"an RX buffer of {rx_buffer} bytes with a margin of {margin} cannot hold one "
                "80-character line; use at least 90 (GRBL's is 128)"
            )
        self.port = port
        self.ser = port.serial
        self.mode = mode
        self.budget = rx_buffer - margin
        self.poll_interval = 1.0 / min(poll_hz, 5.0)  # GRBL's docs: no more than 5 Hz
        self.banner_timeout = banner_timeout
        self.version = ""
        self.state = "Unknown"
        self.mpos: tuple[float, ...] = ()
        self.messages: list[str] = []
        self._rx = bytearray()
        self._status_pending = False
        self._last_poll = 0.0
        self.bytes_sent = 0

    # ---- low level ------------------------------------------------------------------------

    def _write(self, data: bytes) -> None:
        self.ser.write(data)
        self.bytes_sent += len(data)

    def _lines(self, timeout: float) -> list[str]:
        """Complete lines received within ``timeout`` (returns as soon as there are some)."""
        end = time.monotonic() + timeout
        while True:
            n = self.ser.in_waiting
            chunk = self.ser.read(n if n else 1)
            if chunk:
                self._rx += chunk
            if b"\n" in self._rx:
                *done, rest = self._rx.split(b"\n")
                self._rx = bytearray(rest)
                out = [d.decode("ascii", "replace").strip() for d in done]
                out = [o for o in out if o]
                if out:
                    return out
            if time.monotonic() >= end:
                return []

    def _handle_push(self, line: str) -> None:
        """Status reports, messages and banners that are not replies to a line."""
        if line.startswith("<") and line.endswith(">"):
            self._status_pending = False
            fields = line[1:-1].split("|")
            self.state = fields[0]
            for f in fields[1:]:
                if f.startswith(("MPos:", "WPos:")):
                    with contextlib.suppress(ValueError):
                        self.mpos = tuple(float(v) for v in f[5:].split(","))
        elif line.startswith("[") or line.startswith(">"):
            self.messages.append(line)
            log.info("grbl: %s", line)

    def poll_status(self, force: bool = False) -> None:
        now = time.monotonic()
        # Re-arm after 2 s without a report: GRBL ignores a `?` while one is being generated.
        if force or (
            now - self._last_poll >= self.poll_interval
            and (not self._status_pending or now - self._last_poll > 2.0)
        ):
            self._write(b"?")
            self._status_pending = True
            self._last_poll = now

    # ---- start-up -------------------------------------------------------------------------

    def connect(self, unlock: bool = False, wake_after: float = 2.5) -> str:
        """Wait for the banner; report or (with ``unlock``) clear an alarm. Returns the version."""
        t0 = time.monotonic()
        reset_sent = False
        alarm_msg = False
        while True:
            left = self.banner_timeout - (time.monotonic() - t0)
            if left <= 0:
                raise BannerTimeout(
                    f"no GRBL banner from {self.port.url} within {self.banner_timeout:g} s "
                    '(expected "Grbl 1.1..."); check the port, the baud rate (GRBL uses '
                    "115200) and that the controller runs GRBL 1.1"
                )
            if not reset_sent and time.monotonic() - t0 >= min(wake_after, self.banner_timeout / 2):
                self._write(b"\x18")  # a controller that did not reset on open prints it now
                reset_sent = True
            for line in self._lines(min(left, 0.1)):
                m = _BANNER.match(line)
                if m:
                    self.version = m.group(1) + m.group(2)
                    if not self.version.startswith("1.1"):
                        raise GrblError(
                            f"{self.port.url} runs Grbl {self.version}; DHI speaks GRBL 1.1"
                        )
                    alarm_msg = False
                    break
            else:
                continue
            break
        # Collect what follows the banner ([MSG:'$H'|'$X' to unlock] in alarm) and the state.
        end = time.monotonic() + 1.0
        self.poll_status(force=True)
        while time.monotonic() < end:
            for line in self._lines(0.05):
                if "to unlock" in line:
                    alarm_msg = True
                self._handle_push(line)
            if not self._status_pending:
                break
        if alarm_msg or self.state.startswith("Alarm"):
            if not unlock:
                raise MachineAlarm(
                    0,
                    f"the machine at {self.port.url} is in alarm (locked): home it ($H) or pass "
                    "--unlock to clear the lock with $X; make sure the pen is up first",
                )
            self.command("$X")
            self.poll_status(force=True)
        return self.version

    # ---- send-response --------------------------------------------------------------------

    def command(self, line: str, timeout: float = 10.0) -> list[str]:
        """Send one line and wait for its ``ok``; returns the lines that came before it."""
        self._write(line.encode("ascii") + b"\n")
        got: list[str] = []
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for r in self._lines(0.1):
                if r == "ok":
                    return got
                if r.startswith("error:"):
                    raise LineError(_code(r), 0, line)
                if r.startswith("ALARM:"):
                    code = _code(r)
                    raise MachineAlarm(code, f"ALARM:{code} after {line!r}: {alarm_meaning(code)}")
                self._handle_push(r)
                got.append(r)
        raise GrblError(f"no reply to {line!r} within {timeout:g} s")

    # ---- streaming ------------------------------------------------------------------------

    def stream(
        self,
        job: Job,
        control: Control | None = None,
        on_progress: Callable[[Progress], None] | None = None,
    ) -> StreamResult:
        control = control or Control()
        total = len(job.lines)
        queue: list[tuple[int, str]] = [(-1, ln) for ln in job.prelude]
        queue += [(i, job.lines[i]) for i in range(job.start, total)]
        cost = list(job.line_cost) if len(job.line_cost) == total else [1.0] * total
        done_cost = sum(cost[: job.start])
        total_cost = max(sum(cost), 1e-9)
        pending: deque[tuple[int, int, str]] = deque()  # (program index, bytes, text)
        in_flight = 0
        nxt = 0
        acked = job.start
        paused = False
        t0 = time.monotonic()
        cost_at_start = done_cost
        last_report = 0.0

        def report(force: bool = False) -> None:
            nonlocal last_report
            now = time.monotonic()
            if on_progress is None or (not force and now - last_report < 0.1):
                return
            last_report = now
            elapsed = now - t0
            run = done_cost - cost_at_start
            eta = None
            if run > 0 and elapsed > 0.5:
                eta = (total_cost - done_cost) * elapsed / run
            on_progress(Progress(acked, total, self.state, elapsed, eta, self.mpos))

        try:
            while nxt < len(queue) or pending:
                if control.want_stop:
                    raise Stopped(control.stop_reason)
                if control.want_pause and not paused:
                    self._write(b"!")
                    paused = True
                    self.poll_status(force=True)
                elif paused and not control.want_pause:
                    self._write(b"~")
                    paused = False
                    self.poll_status(force=True)
                # Fill GRBL's buffer (or send one line in send-response mode).
                while nxt < len(queue) and not paused:
                    idx, text = queue[nxt]
                    data = text.encode("ascii", "replace") + b"\n"
                    one_at_a_time = self.mode == "response" or _EEPROM.match(text)
                    if pending and (one_at_a_time or in_flight + len(data) > self.budget):
                        break
                    self._write(data)
                    pending.append((idx, len(data), text))
                    in_flight += len(data)
                    nxt += 1
                    if one_at_a_time:
                        break
                self.poll_status()
                for r in self._lines(0.02):
                    if r == "ok" or r.startswith("error:"):
                        if not pending:
                            continue  # a stray reply (e.g. to a line sent before we opened)
                        idx, n, text = pending.popleft()
                        in_flight -= n
                        if r != "ok":
                            raise LineError(_code(r), idx + 1, text)
                        if idx >= 0:
                            acked = idx + 1
                            done_cost += cost[idx]
                            if job.journal is not None:
                                job.journal.ack(acked)
                    elif r.startswith("ALARM:"):
                        code = _code(r)
                        line = pending[0][0] + 1 if pending else acked
                        raise MachineAlarm(
                            code,
                            f"ALARM:{code} near line {line}: {alarm_meaning(code)}",
                            line,
                        )
                    elif _BANNER.match(r):
                        raise GrblError(
                            "the controller reset itself during the plot (its banner came "
                            f"again after line {acked}); check its power and cable, then "
                            "rerun with --resume"
                        )
                    else:
                        self._handle_push(r)
                report()
            # Wait for the machine to finish the planner's last moves.
            self._wait_idle(control)
            report(force=True)
        except GrblError as exc:
            cause = exc
            try:
                self.safe_stop(job.restore, alarm=isinstance(exc, MachineAlarm))
            except GrblError as stop_exc:
                cause = GrblError(f"{exc}; then the safe stop failed too: {stop_exc}")
                raise cause from None
            raise
        return StreamResult(
            acked, total, time.monotonic() - t0, self.bytes_sent, "done", self.messages
        )

    def _wait_idle(self, control: Control, timeout: float = 3600.0) -> None:
        end = time.monotonic() + timeout
        self.poll_status(force=True)
        while time.monotonic() < end:
            if control.want_stop:
                raise Stopped(control.stop_reason)
            for r in self._lines(0.05):
                if r.startswith("ALARM:"):
                    code = _code(r)
                    raise MachineAlarm(code, f"ALARM:{code} at the end: {alarm_meaning(code)}")
                self._handle_push(r)
            if self.state == "Idle" and not self._status_pending:
                return
            self.poll_status()

    def safe_stop(self, restore: Sequence[str], alarm: bool = False, timeout: float = 10.0) -> str:
        """Feed hold, wait for Hold:0, soft reset, restore modal state, lift the pen."""
        notes = []
        if not alarm:
            self._write(b"!")
            end = time.monotonic() + timeout
            self.poll_status(force=True)
            while time.monotonic() < end:
                for r in self._lines(0.05):
                    self._handle_push(r)
                if self.state in ("Hold:0", "Idle", "Alarm") and not self._status_pending:
                    break
                self.poll_status()
        self._write(b"\x18")
        got_alarm = False
        end = time.monotonic() + timeout
        banner = False
        while time.monotonic() < end and not banner:
            for r in self._lines(0.05):
                if r.startswith("ALARM:"):
                    got_alarm = True
                if _BANNER.match(r):
                    banner = True
                self._handle_push(r)
        if not banner:
            raise GrblError("the controller did not come back after a soft reset; power-cycle it")
        # The lock message follows the banner when the controller is in alarm.
        for r in self._lines(0.2):
            if "to unlock" in r:
                got_alarm = True
            self._handle_push(r)
        if got_alarm or alarm:
            # Lifting the pen is the one safe move; $X only clears the lock for it.
            self.command("$X")
            notes.append("unlocked with $X to lift the pen")
        for line in restore:
            self.command(line)
        return "; ".join(notes)


def _code(reply: str) -> int:
    try:
        return int(reply.split(":", 1)[1])
    except (IndexError, ValueError):
        return -1
