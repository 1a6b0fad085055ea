"""Daemon operations: export, plot with progress, plot_status / cancel / hand-over across clients."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from daemon_harness import DaemonProcess

from daemon.client import Client, DHIError, Progress, Reply
from daemon.ops import Job
from daemon.plot import ops as plot_ops
from daemon.protocol import BadInput, Cancelled

SAMPLES = Path(__file__).resolve().parents[2] / "samples" / "plot"
HOUSE = json.loads((SAMPLES / "house.graph.json").read_text())


@pytest.fixture
def plotd(daemon: DaemonProcess) -> DaemonProcess:
    """The session's daemon (fakegrbl:// journals go to a temporary folder, see journal.py)."""
    return daemon


# ---- in-process: the handlers themselves, quick ----------------------------------------------


def test_export_in_process() -> None:
    out = plot_ops.export(Job("e1", "export", {"drawing": HOUSE, "profile": "grbl-z"}, {})).result
    assert out["format"] == "gcode" and out["lines"] == len(out["text"].splitlines())
    with pytest.raises(BadInput, match="NaN"):
        bad = {"width": 9, "height": 9, "vertices": [[0, 0], [float("nan"), 1]], "edges": [[0, 1]]}
        plot_ops.export(Job("e2", "export", {"drawing": bad}, {}))


def test_plot_in_process_and_cancel(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import threading

    monkeypatch.setenv("DHI_STATE_DIR", str(tmp_path))
    args = {"drawing": HOUSE, "profile": "grbl-z", "port": "fakegrbl://?speed=0"}
    done = plot_ops.plot(Job("p1", "plot", args, {})).result
    assert done["status"] == "done" and done["acked"] == done["total"]
    job = Job("p2", "plot", {**args, "port": "fakegrbl://?speed=2"}, {})
    threading.Timer(1.5, job.cancel, args=("cancelled by request",)).start()
    with pytest.raises(Cancelled, match="stopped safely"):
        plot_ops.plot(job)
    st = plot_ops.plot_status(Job("s", "plot_status", {"id": "p2"}, {})).result["plot"]
    assert st["status"] == "stopped"


# ---- through a real daemon -------------------------------------------------------------------


def _status(client: Client, pid: str) -> dict:
    return client.call("plot_status", {"id": pid}).result["plot"]


def test_export_gcode_and_svg(plotd: DaemonProcess) -> None:
    with Client(plotd.endpoint) as c:
        g = c.call("export", {"drawing": HOUSE, "profile": "seed-cnc"}).result
        assert g["format"] == "gcode" and g["text"].startswith("(DHI seed-cnc)")
        assert max(len(ln) for ln in g["text"].splitlines()) <= 80
        assert g["after"]["pen_up_mm"] < g["before"]["pen_up_mm"]
        s = c.call("export", {"drawing": HOUSE, "profile": "dobot-svg"}).result
        assert s["format"] == "svg" and 'viewBox="0 0 64 64"' in s["text"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ({}, '"drawing" is required'),
        ({"drawing": {"width": 10, "height": 10, "vertices": [], "edges": []}}, "empty"),
        ({"drawing": HOUSE, "profile": "nope"}, "no profile named"),
        ({"drawing": HOUSE, "order": "magic"}, "order"),
        (
            {
                "drawing": {
                    "units": "mm",
                    "width": 10,
                    "height": 10,
                    "layers": [{"strokes": [[[0, 0], [500, 0]]]}],
                }
            },
            "--fit",
        ),  # fmt: skip
    ],
)
def test_export_bad_input(plotd: DaemonProcess, args: dict, message: str) -> None:
    with Client(plotd.endpoint) as c, pytest.raises(DHIError) as err:
        c.call("export", args)
    assert err.value.code == "bad_input"
    assert message in err.value.message


def test_plot_streams_progress_to_done(plotd: DaemonProcess) -> None:
    seen: list[Progress] = []
    with Client(plotd.endpoint, timeout=60) as c:
        reply = c.call(
            "plot",
            {"drawing": HOUSE, "profile": "grbl-z", "port": "fakegrbl://?speed=0"},
            on_progress=seen.append,
        )
    assert reply.result["status"] == "done"
    assert reply.result["acked"] == reply.result["total"] > 50
    assert seen and seen[0].stage == "optimising"


def test_plot_bad_port_is_a_clear_error(plotd: DaemonProcess) -> None:
    with Client(plotd.endpoint) as c, pytest.raises(DHIError, match="no serial port"):
        c.call("plot", {"drawing": HOUSE, "port": "/dev/ttyNOPE9"})


def test_second_client_sees_status_and_cancels(plotd: DaemonProcess) -> None:
    a = Client(plotd.endpoint, timeout=60)
    b = Client(plotd.endpoint)
    try:
        a.ensure_connected()
        rid = a.send("plot", {"drawing": HOUSE, "profile": "grbl-z", "port": "fakegrbl://?speed=3"})
        events = a.events(rid)
        for ev in events:  # wait until lines are flowing
            if isinstance(ev, Progress) and ev.stage.startswith("line"):
                break
        st = _status(b, rid)
        assert st["status"] in ("running", "paused") and st["total"] > 0
        paused = b.call("plot_pause", {"id": rid, "pause": True}).result["plot"]
        assert paused["status"] == "paused"
        b.call("plot_pause", {"id": rid, "pause": False})
        b.cancel(rid)
        with pytest.raises(DHIError) as err:
            for _ in events:
                pass
        assert err.value.code == "cancelled" and "stopped safely" in err.value.message
        st = _status(b, rid)
        assert st["status"] == "stopped" and st["acked"] < st["total"]
    finally:
        a.close()
        b.close()


def test_plot_survives_its_client_leaving(plotd: DaemonProcess) -> None:
    a = Client(plotd.endpoint, timeout=60)
    a.ensure_connected()
    rid = a.send("plot", {"drawing": HOUSE, "profile": "grbl-z", "port": "fakegrbl://?speed=20"})
    for ev in a.events(rid):
        if isinstance(ev, Progress) and ev.stage.startswith("line"):
            break
        assert not isinstance(ev, Reply)
    a.close()  # the GIMP plug-in hands the job over and returns
    with Client(plotd.endpoint) as b:
        deadline = time.time() + 40
        st = _status(b, rid)
        while st["status"] not in ("done", "failed", "stopped") and time.time() < deadline:
            time.sleep(0.2)
            st = _status(b, rid)
        assert st["status"] == "done", st
        assert st["handed_over"] and st["acked"] == st["total"]
        listed = b.call("plot_status", {}).result["plots"]
        assert rid in {p["id"] for p in listed}
