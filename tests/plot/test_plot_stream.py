"""Streaming real G-code to the GRBL 1.1 emulator over a pty that pyserial opens."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import serial
from plot_helpers import as_grbl_sees_it, pen_is_up, program_for

from daemon.plot.fakegrbl import FakeGrbl
from daemon.plot.grbl import (
    BannerTimeout,
    Control,
    GrblStreamer,
    LineError,
    MachineAlarm,
    PortError,
    Stopped,
    open_port,
)
from daemon.plot.journal import Journal, journal_path
from daemon.plot.plotjob import PlotOptions, ResumeError, plot_program

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def state_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("DHI_STATE_DIR", str(tmp_path / "state"))
    return tmp_path / "state"


def test_every_line_arrives_in_order_without_overflow() -> None:
    program = program_for(60)
    with FakeGrbl(speed=0) as emu:
        result = plot_program(program, PlotOptions(port=emu.path))
        assert emu.wait_idle(5)
        assert result.acked == result.total == len(program.lines)
        assert emu.log.lines == [as_grbl_sees_it(ln) for ln in program.lines]
        assert emu.overflow_bytes == 0
        assert emu.max_rx_fill <= 128
        assert "error" not in " ".join(emu.log.responses)
        assert pen_is_up(emu, "grbl-servo")
    state = Journal.load(journal_path(emu.path))
    assert state is not None and state.status == "done" and state.acked == len(program.lines)


def test_send_response_mode_keeps_one_line_in_flight() -> None:
    program = program_for(15)
    with FakeGrbl(speed=0) as emu:
        plot_program(program, PlotOptions(port=emu.path, mode="response"))
        assert emu.log.lines == [as_grbl_sees_it(ln) for ln in program.lines]
        assert emu.max_rx_fill <= max(len(ln) for ln in program.lines) + 1


def test_the_emulator_catches_a_sender_that_overruns_the_buffer() -> None:
    with FakeGrbl(speed=0) as emu:
        ser = serial.serial_for_url(emu.path, 115200, timeout=1)
        try:
            assert b"Grbl 1.1h" in ser.read_until(b"help]\r\n")
            # 20 lines written blindly: more than 128 bytes reach a buffer that drains slowly
            # because the planner fills (moves at speed 0 would drain it, so hold first).
            ser.write(b"!")
            time.sleep(0.05)
            ser.write(b"G0 X1 Y1\n" * 20)
            time.sleep(0.3)
        finally:
            ser.close()
        assert emu.overflow_bytes == 20 * 9 - 128


def test_feed_hold_pauses_and_resume_finishes() -> None:
    program = program_for(30, profile="grbl-z")
    control = Control()
    states: list[str] = []

    with FakeGrbl(speed=40) as emu:

        def driver() -> None:
            time.sleep(0.6)
            control.pause()
            time.sleep(0.8)
            states.append(emu.status_report())
            acked_while_paused.append(emu.lines_ok)
            time.sleep(0.4)
            acked_while_paused.append(emu.lines_ok)
            control.resume()

        acked_while_paused: list[int] = []
        t = threading.Thread(target=driver)
        t.start()
        t0 = time.monotonic()
        result = plot_program(program, PlotOptions(port=emu.path), control)
        elapsed = time.monotonic() - t0
        t.join()
        # `?` at most 5 Hz, plus the few forced ones (connect, pause, resume, the end).
        assert emu.log.realtime.count(b"?") <= 5 * elapsed + 6
        assert result.acked == len(program.lines)
        assert states and states[0].startswith("<Hold:0")
        assert acked_while_paused[0] == acked_while_paused[1]  # nothing ran while held
        # While held GRBL parses nothing, so character counting filled the buffer to its
        # budget: it stops when the next line no longer fits, so within one line of it.
        from daemon.plot.grbl import RX_BUFFER, SAFETY_MARGIN

        budget = RX_BUFFER - SAFETY_MARGIN
        longest = max(len(ln.encode()) + 1 for ln in program.lines)
        assert budget - longest < emu.max_rx_fill <= budget
        assert b"!" in emu.log.realtime and b"~" in emu.log.realtime
        assert emu.log.lines == [as_grbl_sees_it(ln) for ln in program.lines]
        assert emu.overflow_bytes == 0


def test_cancel_is_a_safe_stop_without_alarm_and_lifts_the_pen() -> None:
    program = program_for(40, profile="grbl-z")
    control = Control()
    with FakeGrbl(speed=30) as emu:
        threading.Timer(0.8, control.stop, args=("test cancel",)).start()
        with pytest.raises(Stopped, match="test cancel"):
            plot_program(program, PlotOptions(port=emu.path), control)
        rt = emu.log.realtime
        assert rt.index(b"!") < rt.index(b"\x18")  # hold first, then reset
        assert not any(r.startswith("ALARM") for r in emu.log.responses)
        assert emu.state == "Idle"
        assert emu.wait_idle(5)
        assert pen_is_up(emu, "grbl-z")
        assert emu.overflow_bytes == 0
    state = Journal.load(journal_path(emu.path))
    assert state is not None and state.status == "stopped" and 0 < state.acked < len(program.lines)


def test_error_reports_line_text_and_meaning_and_lifts_the_pen() -> None:
    program = program_for(20)
    bad = 25  # the emulator answers the 25th line it parses with error:20
    with FakeGrbl(speed=0, error_at={bad: 20}) as emu:
        with pytest.raises(LineError) as err:
            plot_program(program, PlotOptions(port=emu.path))
        assert err.value.code == 20
        assert err.value.line == bad
        assert err.value.text == program.lines[bad - 1]
        assert "Unsupported or invalid g-code command" in str(err.value)
        assert emu.wait_idle(5)
        assert pen_is_up(emu, "grbl-servo")


def test_alarm_stops_the_job_names_it_and_lifts_the_pen() -> None:
    program = program_for(20, profile="grbl-z")
    with FakeGrbl(speed=0, alarm_at={30: 1}) as emu:
        with pytest.raises(MachineAlarm) as err:
            plot_program(program, PlotOptions(port=emu.path))
        assert err.value.code == 1
        assert "Hard limit" in str(err.value)
        assert emu.wait_idle(5)
        assert pen_is_up(emu, "grbl-z")


def test_reset_while_moving_gives_alarm_3_and_locks_until_unlock() -> None:
    with FakeGrbl(speed=1) as emu:
        port = open_port(emu.path)
        try:
            s = GrblStreamer(port)
            s.connect()
            s.command("G21 G90")
            s._write(b"G1 X50 F100\n")
            time.sleep(0.3)
            s._write(b"\x18")
            deadline = time.time() + 2
            seen: list[str] = []
            while time.time() < deadline and not any("unlock" in x for x in seen):
                seen += s._lines(0.1)
            assert "ALARM:3" in seen
            with pytest.raises(LineError, match="error:9"):
                s.command("G0 X0")
            s.command("$X")
            s.command("G0 X0")
        finally:
            port.close()


def test_machine_in_alarm_at_start_is_reported_unless_unlock() -> None:
    program = program_for(5)
    with FakeGrbl(speed=0, homing=True) as emu:
        with pytest.raises(MachineAlarm, match="--unlock"):
            plot_program(program, PlotOptions(port=emu.path))
        result = plot_program(program, PlotOptions(port=emu.path, unlock=True))
        assert result.acked == len(program.lines)


def test_no_banner_times_out_with_a_message() -> None:
    with FakeGrbl(silent=True) as emu:
        t0 = time.monotonic()
        with pytest.raises(BannerTimeout, match="no GRBL banner"):
            plot_program(program_for(3), PlotOptions(port=emu.path, banner_timeout=1.0))
        assert time.monotonic() - t0 < 3


def test_missing_and_busy_ports() -> None:
    with pytest.raises(PortError, match="no serial port at /dev/ttyDOESNOTEXIST"):
        open_port("/dev/ttyDOESNOTEXIST")
    with FakeGrbl(speed=0) as emu:
        first = open_port(emu.path)
        try:
            with pytest.raises(PortError, match="busy"):
                open_port(emu.path)
        finally:
            first.close()


def test_fakegrbl_url_runs_an_emulator() -> None:
    program = program_for(10)
    result = plot_program(program, PlotOptions(port="fakegrbl://?speed=0"))
    assert result.acked == len(program.lines)


def test_resume_after_the_sender_is_killed(tmp_path: Path, state_dir: Path) -> None:
    """Kill `dhi plot` mid-plot, then `--resume` continues at the exact line."""
    drawing = REPO / "samples" / "plot" / "house.graph.json"
    from daemon.plot.pipeline import prepare
    from daemon.plot.profiles import load_profile
    from daemon.plot.readers import read_path

    program = prepare(read_path(drawing), load_profile("grbl-z")).program()
    with FakeGrbl(speed=25) as emu:  # resets on open, like a USB Arduino
        env = {**os.environ, "DHI_STATE_DIR": str(state_dir), "PYTHONPATH": str(REPO)}
        cmd = [sys.executable, "-m", "daemon.plot.cli", "plot", str(drawing), "--port", emu.path,
               "--profile", "grbl-z", "-q", "--banner-timeout", "3"]  # fmt: skip
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        path = journal_path(emu.path)
        deadline = time.time() + 20
        while time.time() < deadline:
            st = Journal.load(path)
            if st is not None and st.acked > 40:
                break
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(5)
        first = Journal.load(path)
        assert first is not None and first.status == "running"
        killed_at = first.acked
        assert 40 < killed_at < len(program.lines)
        emu.wait_idle(10)  # GRBL finishes what it had buffered
        n_before = len(emu.log.lines)
        # A different program must not resume.
        with pytest.raises(ResumeError, match="different program"):
            plot_program(program_for(3, "grbl-z"), PlotOptions(port=emu.path, resume=True))
        again = subprocess.run([*cmd, "--resume"], env=env, capture_output=True, text=True)
        assert again.returncode == 0, again.stderr
        assert f"plotted {len(program.lines)}/{len(program.lines)}" in again.stdout
        resumed = emu.log.lines[n_before:]
        prelude = program.resume_prelude(killed_at)
        assert resumed[: len(prelude)] == [as_grbl_sees_it(x) for x in prelude]
        assert resumed[len(prelude) :] == [as_grbl_sees_it(x) for x in program.lines[killed_at:]]
        assert emu.overflow_bytes == 0
        assert pen_is_up(emu, "grbl-z")
    again = subprocess.run([*cmd, "--resume"], env=env, capture_output=True, text=True)
    assert again.returncode == 1 and "nothing to resume" in again.stderr


def test_socket_url_streams_through_a_tcp_bridge() -> None:
    """socket://HOST:PORT (an ESP32 or ser2net bridge) works like a serial device."""
    import select as sel
    import socket
    import termios
    import tty

    program = program_for(10)
    with FakeGrbl(speed=0, reset_on_open=False) as emu:
        server = socket.socket()
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        stop = threading.Event()

        def bridge() -> None:
            conn, _ = server.accept()
            fd = os.open(emu.path, os.O_RDWR | os.O_NOCTTY)
            tty.setraw(fd, termios.TCSANOW)
            try:
                conn.sendall(b"\r\nGrbl 1.1h ['$' for help]\r\n")  # a bridge's own greeting
                while not stop.is_set():
                    r, _, _ = sel.select([conn, fd], [], [], 0.05)
                    if conn in r:
                        data = conn.recv(4096)
                        if not data:
                            break
                        os.write(fd, data)
                    if fd in r:
                        conn.sendall(os.read(fd, 4096))
            finally:
                os.close(fd)
                conn.close()

        t = threading.Thread(target=bridge, daemon=True)
        t.start()
        try:
            port = f"socket://127.0.0.1:{server.getsockname()[1]}"
            result = plot_program(program, PlotOptions(port=port))
            assert result.acked == len(program.lines)
            assert emu.log.lines == [as_grbl_sees_it(ln) for ln in program.lines]
        finally:
            stop.set()
            t.join(2)
            server.close()
