"""A GRBL 1.1 emulator on a pseudo-terminal, written from GRBL's interface documentation.

It stands in for the plotter we do not have in tests and demos.  pyserial opens its pty like a
USB serial port, and it speaks GRBL 1.1's serial protocol:

* a 128-byte receive buffer fed at the serial line rate (``baud``, 10 bits a byte), from which
  complete lines are parsed, like GRBL's main loop; every byte that arrives while the buffer is
  full is counted in ``overflow_bytes`` (GRBL silently drops it; tests treat it as a failure);
* the banner ``Grbl 1.1h ['$' for help]`` after a reset, and on open (a USB Arduino resets when
  DTR rises; the pty's hang-up state stands in for DTR);
* ``ok`` / ``error:N`` per line (error:1, 2, 9, 11, 20-28, 33, 36 as GRBL's parser does),
  ``ALARM:N`` push messages, ``[MSG:...]`` feedback;
* real-time bytes that never enter the buffer: ``?`` status reports
  (``<Idle|MPos:...|FS:...>``), ``!`` feed hold (``Hold:1`` while decelerating, then
  ``Hold:0``), ``~`` resume, 0x18 soft reset (``ALARM:3`` when reset in motion, then G-code is
  locked with error:9 until ``$X``);
* a 15-block planner that runs moves in (scaled) real time: ``speed`` = 10 runs ten times
  faster than the feed rates say; ``speed=0`` executes instantly.

Failure injection for tests: ``error_at`` (answer line k with error:N), ``alarm_at`` (raise
ALARM:N after line k), ``silent`` (a device that never answers).

``fakegrbl://`` port URLs (``fakegrbl://?speed=20&baud=115200``) start one in-process; run
``python -m daemon.plot.fakegrbl`` to get one on a pty path for another process.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import select
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass, field
from urllib.parse import parse_qs, urlparse

VERSION = "1.1h"
BANNER = f"\r\nGrbl {VERSION} ['$' for help]\r\n"
RX_BUFFER_SIZE = 128  # grbl/serial.h; the ring holds RX_BUFFER_SIZE bytes (RX_RING_BUFFER = +1)
LINE_BUFFER_SIZE = 80  # grbl/protocol.h
PLANNER_BLOCKS = 15  # BLOCK_BUFFER_SIZE 16, one slot kept free
_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)")
_VALUE_WORDS = set("FSPXYZIJKRNTL")


class _GcodeError(Exception):
    def __init__(self, code: int) -> None:
        self.code = code


@dataclass
class _Block:
    start: tuple[float, float, float]
    target: tuple[float, float, float]
    duration: float  # seconds at speed 1
    feed: float
    done: float = 0.0  # seconds executed


@dataclass
class _Wait:
    kind: str  # "slot", "sync", "dwell"
    line_no: int
    until: float = 0.0
    action: object = None  # callable run when the wait ends, before "ok"


@dataclass
class FakeGrblLog:
    lines: list[str] = field(default_factory=list)  # every line received, as GRBL saw it
    responses: list[str] = field(default_factory=list)
    realtime: list[bytes] = field(default_factory=list)
    resets: int = 0
    opens: int = 0


class FakeGrbl:
    def __init__(
        self,
        speed: float = 1.0,
        baud: int | None = 115200,
        rx_size: int = RX_BUFFER_SIZE,
        reset_on_open: bool = True,
        boot_delay: float = 0.05,
        max_rate: float = 6000.0,
        error_at: dict[int, int] | None = None,
        alarm_at: dict[int, int] | None = None,
        silent: bool = False,
        hold_decel: float = 0.05,
        homing: bool = False,
    ) -> None:
        self.speed = speed
        self.byte_time = 10.0 / baud if baud else 0.0
        self.rx_size = rx_size
        self.reset_on_open = reset_on_open
        self.boot_delay = boot_delay
        self.max_rate = max_rate
        self.error_at = dict(error_at or {})
        self.alarm_at = dict(alarm_at or {})
        self.silent = silent
        self.hold_decel = hold_decel
        self.homing = homing  # $22=1: boots locked in alarm until $H or $X
        self.log = FakeGrblLog()
        self.overflow_bytes = 0
        self.max_rx_fill = 0
        self.lines_ok = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.path = ""
        self._master = -1
        self._power_on()

    # ---- machine state ----------------------------------------------------------------------

    def _power_on(self) -> None:
        self._wire: deque[tuple[float, int]] = deque()
        self._wire_free = 0.0
        self._out: deque[tuple[float, bytes]] = deque()
        self._tx_free = 0.0
        self._last_step = time.monotonic()
        self.pos = [0.0, 0.0, 0.0]  # machine position of the executed motion
        self._parser_pos = [0.0, 0.0, 0.0]
        self.state = "Idle"
        self._soft_reset_state()

    def _soft_reset_state(self) -> None:
        # Bytes still on the wire and replies already queued survive a reset; the buffer doesn't.
        self.rx = bytearray()
        self._planner: deque[_Block] = deque()
        self._wait: _Wait | None = None
        self._line = bytearray()
        self._line_flags: set[str] = set()
        self._parser_pos = list(self.pos)
        self.hold: int | None = None  # None, 1 (decelerating) or 0 (held)
        self._hold_until = 0.0
        self.feed: float | None = None
        self.motion = 0
        self.absolute = True
        self.inches = False
        self.spindle = "M5"
        self.spindle_speed = 0.0
        self._dwell_active = False

    # ---- lifecycle ----------------------------------------------------------------------------

    def start(self) -> str:
        master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        os.close(slave)  # closed until a client opens it: its hang-up state tells us when
        os.set_blocking(master, False)
        self._master = master
        self._thread = threading.Thread(target=self._run, name="fakegrbl", daemon=True)
        self._thread.start()
        return self.path

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        if self._master >= 0:
            os.close(self._master)
            self._master = -1

    def __enter__(self) -> FakeGrbl:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---- the loop -------------------------------------------------------------------------------

    def _run(self) -> None:
        poller = select.poll()
        poller.register(self._master, select.POLLIN)
        client_open = False
        while not self._stop.is_set():
            busy = self._wire or self._out or self._planner or self._wait or self.rx or self.hold
            events = poller.poll(1 if busy else 20)
            hup = any(ev & select.POLLHUP for _, ev in events)
            now = time.monotonic()
            with self._lock:
                if hup:
                    if client_open:
                        client_open = False
                    time.sleep(0.002)  # nobody there: poll returns at once, so pace it
                    self._out.clear()
                elif not client_open:
                    client_open = True
                    self.log.opens += 1
                    if self.reset_on_open and not self.silent:
                        self._power_on()
                        self._tx_free = now + self.boot_delay
                        self._emit(BANNER, now + self.boot_delay)
                        if self.homing:
                            self.state = "Alarm"
                            self._emit("[MSG:'$H'|'$X' to unlock]\r\n", now + self.boot_delay)
                if client_open:
                    self._read(now)
                self._deliver(now)
                if not self.silent:
                    self._step_motion(now)
                    self._step_parser(now)
                if client_open:
                    self._write(now)

    def _read(self, now: float) -> None:
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, OSError):
            return
        for b in data:
            arrive = max(self._wire_free, now) + self.byte_time
            self._wire_free = arrive
            self._wire.append((arrive, b))

    def _deliver(self, now: float) -> None:
        while self._wire and self._wire[0][0] <= now:
            _, b = self._wire.popleft()
            if self.silent:
                continue
            if b in (0x3F, 0x7E, 0x21, 0x18) or b > 0x7F:
                self.log.realtime.append(bytes([b]))
                self._realtime(b, now)
            elif len(self.rx) >= self.rx_size:
                self.overflow_bytes += 1  # GRBL drops it: the sender broke the protocol
            else:
                self.rx.append(b)
                self.max_rx_fill = max(self.max_rx_fill, len(self.rx))

    def _emit(self, text: str, at: float | None = None) -> None:
        at = time.monotonic() if at is None else at
        data = text.encode()
        start = max(self._tx_free, at)
        self._tx_free = start + self.byte_time * len(data)
        self._out.append((self._tx_free, data))
        for ln in text.split("\r\n"):
            if ln:
                self.log.responses.append(ln)

    def _write(self, now: float) -> None:
        while self._out and self._out[0][0] <= now:
            _, data = self._out.popleft()
            try:
                os.write(self._master, data)
            except OSError:
                return

    # ---- real-time commands ---------------------------------------------------------------------

    def _in_motion(self) -> bool:
        return bool(self._planner) and (self.hold is None or self.hold == 1)

    def _realtime(self, b: int, now: float) -> None:
        if b == 0x3F:  # ?
            self._emit(self.status_report() + "\r\n", now)
        elif b == 0x21:  # ! feed hold
            if self.state in ("Alarm",) or self.hold is not None:
                return
            if self._planner:
                self.hold = 1
                self._hold_until = now + (self.hold_decel / self.speed if self.speed else 0.0)
            else:
                self.hold = 0
        elif b == 0x7E:  # ~ cycle start / resume
            if self.hold is not None and self.state != "Alarm":
                self.hold = None
        elif b == 0x18:  # soft reset
            self.log.resets += 1
            alarm = self._in_motion() or self.state == "Alarm"
            if self._in_motion():
                self._emit("ALARM:3\r\n", now)
            self._soft_reset_state()
            self.state = "Alarm" if alarm else "Idle"
            self._emit(BANNER, now)
            if alarm:
                self._emit("[MSG:'$H'|'$X' to unlock]\r\n", now)

    def status_report(self) -> str:
        if self.state == "Alarm":
            state = "Alarm"
        elif self.hold is not None:
            state = f"Hold:{self.hold}"
        elif self._planner:
            state = "Run"
        else:
            state = "Idle"
        x, y, z = self._current_position()
        feed = self._planner[0].feed if self._planner and self.hold is None else 0
        return f"<{state}|MPos:{x:.3f},{y:.3f},{z:.3f}|FS:{feed:.0f},{self.spindle_speed:.0f}>"

    def _current_position(self) -> tuple[float, float, float]:
        if not self._planner:
            return tuple(self.pos)  # type: ignore[return-value]
        b = self._planner[0]
        f = min(1.0, b.done / b.duration) if b.duration > 0 else 1.0
        return tuple(s + (t - s) * f for s, t in zip(b.start, b.target, strict=True))  # type: ignore[return-value]

    # ---- motion -----------------------------------------------------------------------------------

    def _step_motion(self, now: float) -> None:
        dt, self._last_step = now - self._last_step, now
        if self.hold == 1 and now >= self._hold_until:
            self.hold = 0
        if self.state == "Alarm" or self.hold == 0:
            return
        budget = dt * self.speed if self.speed else math.inf
        while self._planner and budget > 0:
            b = self._planner[0]
            left = b.duration - b.done
            if left <= budget:
                budget -= left
                self.pos = list(b.target)
                self._planner.popleft()
            else:
                b.done += budget
                budget = 0

    # ---- the main loop's line processing --------------------------------------------------------

    def _step_parser(self, now: float) -> None:
        while True:
            if self.hold is not None or self.state == "Check":
                return  # GRBL's suspend loop blocks the main program during a hold
            if self._wait is not None and not self._finish_wait(now):
                return
            line = self._next_line()
            if line is None:
                return
            self._execute(line, now)

    def _next_line(self) -> str | None:
        """Protocol layer: strip spaces/comments, upcase, detect overflow (protocol.c)."""
        while self.rx:
            c = self.rx.pop(0)
            if c in (0x0A, 0x0D):
                text = self._line.decode("ascii", "replace")
                overflow = "overflow" in self._line_flags
                self._line = bytearray()
                self._line_flags = set()
                return "\x00OVERFLOW" if overflow else text
            if self._line_flags:  # inside a comment or past the line limit: discard
                if c == 0x29 and "paren" in self._line_flags:
                    self._line_flags.discard("paren")
                continue
            if c <= 0x20 or c == 0x2F:
                continue
            if c == 0x28:
                self._line_flags.add("paren")
            elif c == 0x3B:
                self._line_flags.add("semicolon")
            elif len(self._line) >= LINE_BUFFER_SIZE - 1:
                self._line_flags.add("overflow")
            else:
                self._line.append(c - 32 if 0x61 <= c <= 0x7A else c)
        return None

    def _finish_wait(self, now: float) -> bool:
        w = self._wait
        assert w is not None
        if w.kind == "slot" and len(self._planner) >= PLANNER_BLOCKS:
            return False
        if w.kind in ("sync", "dwell") and self._planner:
            return False
        if w.kind == "dwell":
            if not self._dwell_active:
                self._dwell_active = True
                w.until = now + (w.until / self.speed if self.speed else 0.0)
            if now < w.until:
                return False
            self._dwell_active = False
        if callable(w.action):
            w.action()
        self._wait = None
        self._reply_ok(w.line_no)
        return True

    def _reply_ok(self, line_no: int) -> None:
        self.lines_ok += 1
        self._emit("ok\r\n")
        alarm = self.alarm_at.pop(line_no, None)
        if alarm is not None:
            self._raise_alarm(alarm)

    def _raise_alarm(self, code: int) -> None:
        self._planner.clear()
        self.state = "Alarm"
        self._emit(f"ALARM:{code}\r\n")
        if code in (1, 2):
            self._emit("[MSG:Reset to continue]\r\n")

    def _execute(self, line: str, now: float) -> None:
        self.log.lines.append(line)
        line_no = len(self.log.lines)
        if line_no in self.error_at:
            self._emit(f"error:{self.error_at.pop(line_no)}\r\n")
            return
        if line == "\x00OVERFLOW":
            self._emit("error:11\r\n")
            return
        if line == "":
            self._reply_ok(line_no)
            return
        if line.startswith("$"):
            self._system(line, line_no)
            return
        if self.state == "Alarm":
            self._emit("error:9\r\n")
            return
        try:
            wait = self._gcode(line, line_no)
        except _GcodeError as err:
            self._emit(f"error:{err.code}\r\n")
            return
        if wait is None:
            self._reply_ok(line_no)
        else:
            self._wait = wait
            self._finish_wait(now)

    def _system(self, line: str, line_no: int) -> None:
        if line == "$X":
            if self.state == "Alarm":
                self.state = "Idle"
                self._emit("[MSG:Caution: Unlocked]\r\n")
            self._reply_ok(line_no)
        elif line == "$I":
            self._emit(f"[VER:{VERSION}.20190830:]\r\n[OPT:V,{PLANNER_BLOCKS},{self.rx_size}]\r\n")
            self._reply_ok(line_no)
        elif line == "$G":
            units = "G20" if self.inches else "G21"
            dist = "G90" if self.absolute else "G91"
            feed = self.feed or 0.0
            self._emit(
                f"[GC:G{self.motion} G54 G17 {units} {dist} G94 {self.spindle} M9 T0 "
                f"F{feed:g} S{self.spindle_speed:g}]\r\n"
            )
            self._reply_ok(line_no)
        elif line == "$$":
            self._emit(f"$110={self.max_rate:.3f}\r\n$111={self.max_rate:.3f}\r\n")
            self._reply_ok(line_no)
        elif line == "$H":
            if not self.homing:
                self._emit("error:5\r\n")  # homing is not enabled ($22=0)
                return
            self.pos = [0.0, 0.0, 0.0]
            self._parser_pos = [0.0, 0.0, 0.0]
            self.state = "Idle"
            self._reply_ok(line_no)
        elif re.fullmatch(r"\$\d+=[-+]?[\d.]+", line):
            self._reply_ok(line_no)
        else:
            self._emit("error:3\r\n")

    def _gcode(self, line: str, line_no: int) -> _Wait | None:
        words: dict[str, float] = {}
        gs: list[float] = []
        ms: list[float] = []
        i = 0
        while i < len(line):
            letter = line[i]
            if not "A" <= letter <= "Z":
                raise _GcodeError(1)
            m = _NUMBER.match(line, i + 1)
            if m is None:
                raise _GcodeError(2)
            value = float(m.group())
            i = m.end()
            if letter == "G":
                gs.append(value)
            elif letter == "M":
                ms.append(value)
            elif letter in _VALUE_WORDS:
                if letter in words:
                    raise _GcodeError(25)
                words[letter] = value
            else:
                raise _GcodeError(20)
        motion = None
        dwell = False
        modal_units = modal_dist = None
        for g in gs:
            if g in (0, 1, 2, 3):
                if motion is not None:
                    raise _GcodeError(21)
                motion = int(g)
            elif g == 4:
                dwell = True
            elif g in (20, 21):
                modal_units = g == 20
            elif g in (90, 91):
                modal_dist = g == 90
            elif g in (17, 94, 54, 40, 49, 80):
                pass
            else:
                raise _GcodeError(20)
        spindle = None
        program_end = False
        for mv in ms:
            if mv in (3, 4, 5):
                if spindle is not None:
                    raise _GcodeError(21)
                spindle = f"M{int(mv)}"
            elif mv in (2, 30):
                program_end = True
            elif mv in (0, 1, 7, 8, 9):
                pass
            else:
                raise _GcodeError(20)
        if "N" in words and (words["N"] < 0 or words["N"] > 9999999 or words["N"] % 1):
            raise _GcodeError(27)
        for k in ("F", "S", "P"):
            if words.get(k, 0) < 0:
                raise _GcodeError(4)
        if dwell and "P" not in words:
            raise _GcodeError(28)
        if "P" in words and not dwell:
            raise _GcodeError(36)
        # Modal updates take effect for this block (gcode.c order: feed, spindle, units, dist).
        if modal_units is not None:
            self.inches = modal_units
        if modal_dist is not None:
            self.absolute = modal_dist
        scale = 25.4 if self.inches else 1.0
        if "F" in words:
            self.feed = words["F"] * scale
        axes = [a for a in "XYZ" if a in words]
        if motion is not None:
            self.motion = motion
        elif axes and not dwell:
            motion = self.motion
        if motion in (1, 2, 3) and axes and not self.feed:
            raise _GcodeError(22)
        action = None
        if spindle is not None or "S" in words:
            new_s = words.get("S", self.spindle_speed)
            new_m = spindle or self.spindle

            def action(new_m: str = new_m, new_s: float = new_s) -> None:
                self.spindle, self.spindle_speed = new_m, new_s

        if dwell:
            if action:
                action()
            return _Wait("dwell", line_no, until=words["P"])
        if axes:
            target = list(self._parser_pos)
            for k, a in enumerate("XYZ"):
                if a in words:
                    v = words[a] * scale
                    target[k] = v if self.absolute else target[k] + v
            if not all(math.isfinite(v) for v in target):
                raise _GcodeError(33)
            if action:
                action()
            rate = self.max_rate if motion == 0 else min(self.feed or self.max_rate, self.max_rate)
            dist = math.dist(self._parser_pos, target)
            block = _Block(tuple(self._parser_pos), tuple(target), dist / rate * 60.0, rate)
            self._parser_pos = target

            def enqueue(block: _Block = block) -> None:
                self._planner.append(block)

            return _Wait("slot", line_no, action=enqueue)
        if program_end:
            return _Wait("sync", line_no, action=self._program_end)
        if action is not None:  # spindle changes wait for the planner (laser mode off)
            return _Wait("sync", line_no, action=action)
        return None

    def _program_end(self) -> None:
        self.spindle, self.spindle_speed = "M5", 0.0
        self.absolute = True
        self.motion = 1

    # ---- inspection for tests -----------------------------------------------------------------

    def idle(self) -> bool:
        with self._lock:
            return not self._planner and self._wait is None and not self.rx and not self._wire

    def wait_idle(self, timeout: float = 10.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.idle():
                return True
            time.sleep(0.01)
        return False


def from_url(url: str) -> FakeGrbl:
    """A started emulator for ``fakegrbl://?speed=..&baud=..&rx=..&silent=1&error=LINE:CODE``."""
    q = parse_qs(urlparse(url).query)

    def one(key: str, default: str) -> str:
        return q.get(key, [default])[-1]

    def pairs(key: str) -> dict[int, int]:
        out = {}
        for item in q.get(key, []):
            line, _, code = item.partition(":")
            out[int(line)] = int(code or 1)
        return out

    baud = int(one("baud", "115200"))
    emu = FakeGrbl(
        speed=float(one("speed", "1")),
        baud=baud or None,
        rx_size=int(one("rx", str(RX_BUFFER_SIZE))),
        silent=one("silent", "0") in ("1", "true", "yes"),
        error_at=pairs("error"),
        alarm_at=pairs("alarm"),
    )
    emu.start()
    return emu


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="run a GRBL 1.1 emulator on a pty")
    p.add_argument("--speed", type=float, default=1.0, help="motion speed factor (0 = instant)")
    p.add_argument(
        "--baud", type=int, default=115200, help="serial line rate to emulate (0 = none)"
    )
    args = p.parse_args(argv)
    emu = FakeGrbl(speed=args.speed, baud=args.baud or None)
    print(emu.start(), flush=True)
    try:
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        pass
    finally:
        emu.stop()
        print(f"lines {len(emu.log.lines)}, overflow bytes {emu.overflow_bytes}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
