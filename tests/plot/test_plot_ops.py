"""Daemon operations: export, plot with progress, plot_status / cancel / hand-over across clients."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from daemon_harness import DaemonProcess, start_daemon, stop_daemon

from daemon.client import Client, DHIError, Progress, Reply

SAMPLES = Path(__file__).resolve().parents[2] / "samples" / "plot"
HOUSE = json.loads((SAMPLES / "house.graph.json").read_text())


@pytest.fixture(scope="module")
def plotd(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DaemonProcess]:
    tmp = tmp_path_factory.mktemp("plotd")
    d = start_daemon(tmp, "--workers", "3", env={"DHI_STATE_DIR": str(tmp / "state")})
    yield d
    stop_daemon(d)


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
