"""The applet's parts that need no X display: dial geometry, image helpers, the daemon link."""

from __future__ import annotations

import queue
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import start_daemon, stop_daemon

from daemon.client import Client
from tk_applet import photo
from tk_applet.app import TEXTURE_BUFFERS, _selection_bytes, hatch_request, pick_layer
from tk_applet.light_dial import dial_angles, dial_xy
from tk_applet.link import CONNECTED, DOWN, RECONNECTING, DaemonLink, DoneEvent, StateEvent


def test_applet_dial_follows_the_light_convention() -> None:
    c, r = 100.0, 80.0
    # azimuth 0 = the camera's right (dial right), 90 = away from the camera (dial top)
    assert dial_xy(0, 0, c, r) == pytest.approx((180, 100))
    assert dial_xy(90, 0, c, r) == pytest.approx((100, 20))
    assert dial_xy(270, 45, c, r) == pytest.approx((100, 140))
    assert dial_xy(33, 90, c, r) == pytest.approx((100, 100))  # overhead = the centre
    for az, el in [(0, 0), (45, 30), (135, 40), (200.5, 10), (359, 89)]:
        x, y = dial_xy(az, el, c, r)
        assert dial_angles(x, y, c, r) == pytest.approx((az, el), abs=0.11)
    assert dial_angles(500, 100, c, r) == (0.0, 0.0)  # outside the rim: on the horizon
    assert dial_angles(100, 100, c, r, keep_azimuth=77) == (77, 90)


def test_applet_texture_buffer_names_match_the_hatch_op() -> None:
    pytest.importorskip("torch")
    from daemon.models.hatch_nets import TONES

    assert tuple(f"tex_{t}" for t in TONES) == TEXTURE_BUFFERS


def test_applet_hatch_request_by_name_and_by_buffers() -> None:
    s = {"azimuth": 10.0, "elevation": 20.0, "texture": "pencil", "variant": "dm", "seed": 3}
    img = np.zeros((5, 6, 1), np.uint8)
    args, bufs = hatch_request(s, img)
    assert args == {
        "azimuth": 10.0,
        "elevation": 20.0,
        "variant": "dm",
        "seed": 3,
        "texture": "pencil",
    }
    assert [n for n, _ in bufs] == ["image"]
    tones = np.arange(4 * 7 * 8, dtype=np.uint8).reshape(4, 7, 8)
    args, bufs = hatch_request({**s, "texture": "/some/folder"}, img, tones)
    assert "texture" not in args  # the op takes a name or buffers, never both
    assert [n for n, _ in bufs] == ["image", *TEXTURE_BUFFERS]
    np.testing.assert_array_equal(bufs[2][1][:, :, 0], tones[1])


def test_applet_image_helpers() -> None:
    grey = np.arange(12, dtype=np.uint8).reshape(3, 4)
    assert photo.pnm_bytes(grey) == b"P5 4 3 255\n" + grey.tobytes()
    rgba = np.zeros((2, 2, 4), np.uint8)
    rgba[0, 0] = (0, 0, 0, 255)
    assert photo.pnm_bytes(rgba)[-12:] == bytes([0, 0, 0] + [255] * 9)
    with pytest.raises(ValueError, match="uint8"):
        photo.pnm_bytes(grey.astype(np.float32))
    big = np.zeros((400, 200, 3), np.uint8)
    assert photo.fit(big, 100, 100).shape == (100, 50, 3)
    assert photo.fit(grey, 100, 100) is grey  # never scaled up
    contour = np.full((4, 4, 1), 255, np.uint8)
    layer = np.zeros((4, 4, 4), np.uint8)
    layer[1, 1, 3] = 255
    out = photo.composite(contour, layer)
    assert out[1, 1].tolist() == [0, 0, 0] and out[0, 0].tolist() == [255, 255, 255]
    strip = photo.texture_strip(np.full((4, 64, 80), 128, np.uint8), tile=20)
    assert strip.shape == (20, 4 * 20 + 3 * 2)
    assert pick_layer({"mask_hi": np.zeros((2, 2, 1), np.uint8), "layer": layer}) is layer
    assert _selection_bytes("0x89 0x50 0x4e 0x47") == b"\x89PNG"


def _wait_for(events: queue.Queue, pred, timeout: float = 15.0):
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        try:
            ev = events.get(timeout=0.1)
        except queue.Empty:
            continue
        seen.append(ev)
        if pred(ev):
            return ev
    raise AssertionError(f"no matching event within {timeout} s; saw {seen[-5:]}")


@pytest.mark.slow
def test_applet_link_pushes_settings_and_tracks_restarts(tmp_path: Path) -> None:
    env = {"DHI_CONFIG_DIR": str(tmp_path / "cfg")}
    d = start_daemon(tmp_path, env=env)
    endpoint = d.endpoint
    link = DaemonLink(endpoint, timeout=30, beat=0.2)
    link.start()
    try:
        first = _wait_for(link.events, lambda e: isinstance(e, StateEvent) and e.snapshot)
        assert first.state == CONNECTED and not first.restarted
        link.push_settings({"azimuth": 12.0, "elevation": 34.0})
        pushed = _wait_for(link.events, lambda e: isinstance(e, StateEvent) and e.pushed)
        assert pushed.snapshot["settings"]["azimuth"] == 12.0
        with Client(endpoint, timeout=5) as c:
            assert c.call("settings_get").result["settings"]["elevation"] == 34.0
        # A refused push is reported once and not retried.
        link.push_settings({"elevation": 120.0})
        refused = _wait_for(link.events, lambda e: isinstance(e, DoneEvent))
        assert refused.code == "bad_input" and "elevation" in refused.error
        assert not link.has_pending()

        stop_daemon(d)
        states = []
        _wait_for(
            link.events,
            lambda e: isinstance(e, StateEvent) and (states.append(e.state) or e.state == DOWN),
        )
        lost = [s for s in states if s != CONNECTED]
        assert lost[0] == RECONNECTING  # one missed beat is not yet "down"
        assert link.state == DOWN
        # A change made while the daemon is down is delivered once it is back.
        link.push_settings({"azimuth": 99.0, "elevation": 10.0})
        d = start_daemon(tmp_path, endpoint=endpoint, env=env)
        back = _wait_for(link.events, lambda e: isinstance(e, StateEvent) and e.snapshot)
        assert back.restarted
        if not back.pushed:  # delivered with the first beat, or the one after
            _wait_for(link.events, lambda e: isinstance(e, StateEvent) and e.pushed)
        with Client(endpoint, timeout=5) as c:
            assert c.call("settings_get").result["settings"]["azimuth"] == 99.0

        # A job running when the daemon dies ends with a message instead of waiting forever.
        link.submit("sleep", lambda ctx: ctx.call("sleep", {"seconds": 30}, report_progress=True))
        _wait_for(link.events, lambda e: getattr(e, "kind", "") == "sleep")  # a progress event
        stop_daemon(d)
        done = _wait_for(link.events, lambda e: isinstance(e, DoneEvent) and e.kind == "sleep")
        # A clean shutdown cancels it ("the daemon is shutting down"); a crash is noticed.
        assert done.error and done.code in ("cancelled", "aborted", "unavailable", "timeout")
        # The job thread is free again: a call now fails fast, naming the command to run.
        link.call("ping", "ping")
        ping = _wait_for(link.events, lambda e: isinstance(e, DoneEvent) and e.kind == "ping")
        assert ping.code == "unavailable" and "dhi serve --bind" in ping.error
    finally:
        link.stop()
        stop_daemon(d)


def test_applet_link_cancel(daemon) -> None:
    link = DaemonLink(daemon.endpoint, timeout=60, beat=0.5)
    link.start()
    try:
        link.submit("sleep", lambda ctx: ctx.call("sleep", {"seconds": 20}, report_progress=True))
        _wait_for(link.events, lambda e: getattr(e, "kind", "") == "sleep")
        link.cancel_current()
        done = _wait_for(link.events, lambda e: isinstance(e, DoneEvent) and e.kind == "sleep")
        assert done.error == "cancelled"
        with Client(daemon.endpoint, timeout=5) as c:
            deadline = time.monotonic() + 5
            while c.call("info").result["jobs_in_flight"] and time.monotonic() < deadline:
                time.sleep(0.05)
            assert c.call("info").result["jobs_in_flight"] == 0  # cancelled on the daemon too
    finally:
        link.stop()
