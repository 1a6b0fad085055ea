"""Settings and contour ops against a real daemon subprocess: round trip, persistence, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import start_daemon, stop_daemon

from daemon.client import Client, DHIError


@pytest.fixture
def config_daemon(tmp_path: Path):
    cfg = tmp_path / "config"
    d = start_daemon(tmp_path, "--workers", "2", env={"DHI_CONFIG_DIR": str(cfg)})
    yield d, cfg
    stop_daemon(d)


def test_applet_settings_defaults_and_round_trip(config_daemon) -> None:
    d, cfg = config_daemon
    with Client(d.endpoint, timeout=10) as c:
        first = c.call("settings_get").result
        assert first["settings"]["variant"] == "dm"
        assert 0 <= first["settings"]["elevation"] <= 90
        assert first["path"] == str(cfg / "settings.json")
        got = c.call(
            "settings_set",
            {"azimuth": 400.0, "elevation": 12.5, "variant": "SP", "seed": 7, "texture": "x"},
        ).result
        # Azimuth wraps into [0, 360); variant names are case-insensitive.
        assert got["settings"] == {
            "azimuth": 40.0,
            "elevation": 12.5,
            "variant": "sp",
            "seed": 7,
            "texture": "x",
        }
        assert got["revision"] == first["revision"] + 1
        assert got["persisted"] is True
        partial = c.call("settings_set", {"elevation": 90}).result
        assert partial["settings"]["azimuth"] == 40.0 and partial["settings"]["elevation"] == 90
        assert c.call("settings_get").result["settings"] == partial["settings"]
    on_disk = json.loads((cfg / "settings.json").read_text())
    assert on_disk["settings"] == partial["settings"]
    assert not list(cfg.glob(".settings-*"))  # no temp file left behind


def test_applet_settings_survive_daemon_restart(tmp_path: Path) -> None:
    cfg = tmp_path / "config"
    env = {"DHI_CONFIG_DIR": str(cfg)}
    d = start_daemon(tmp_path, env=env)
    try:
        with Client(d.endpoint, timeout=10) as c:
            before = c.call("settings_set", {"azimuth": 210.0, "elevation": 33.0}).result
    finally:
        stop_daemon(d)
    d = start_daemon(tmp_path, env=env)
    try:
        with Client(d.endpoint, timeout=10) as c:
            after = c.call("settings_get").result
    finally:
        stop_daemon(d)
    assert after["settings"] == before["settings"]
    assert after["revision"] == before["revision"]
    assert after["boot"] != before["boot"]  # clients can tell the daemon restarted


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        ({"elevation": 91}, "between 0 (horizon) and 90"),
        ({"elevation": -0.5}, "between 0 (horizon) and 90"),
        ({"elevation": "high"}, "must be a number"),
        ({"azimuth": True}, "must be a number"),
        ({"azimuth": 1e9}, "azimuth"),
        ({"variant": "xl"}, "one of ['dm', 'sp', 'se']"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"texture": 3}, "texture"),
        ({"colour": "red"}, "unknown setting(s) ['colour']"),
        ({}, "needs at least one of"),
    ],
)
def test_applet_settings_bad_input(daemon, args: dict, needle: str) -> None:
    with Client(daemon.endpoint, timeout=10) as c:
        before = c.call("settings_get").result
        with pytest.raises(DHIError) as err:
            c.call("settings_set", args)
        assert err.value.code == "bad_input"
        assert needle in err.value.message
        # A rejected change leaves every setting as it was.
        assert c.call("settings_get").result["settings"] == before["settings"]


def test_applet_corrupt_settings_file_falls_back_to_defaults(tmp_path: Path) -> None:
    cfg = tmp_path / "config"
    cfg.mkdir()
    (cfg / "settings.json").write_text('{"settings": {"elevation": 300, "azimuth": 10}')
    d = start_daemon(tmp_path, env={"DHI_CONFIG_DIR": str(cfg)})
    try:
        with Client(d.endpoint, timeout=10) as c:
            got = c.call("settings_get").result
            assert "could not be read" in got["warning"]
            fixed = c.call("settings_set", {"elevation": 20}).result
            assert "warning" not in fixed
    finally:
        stop_daemon(d)
    assert json.loads((cfg / "settings.json").read_text())["settings"]["elevation"] == 20


def test_applet_contour_put_get_latest_and_per_source(daemon) -> None:
    gimp = np.full((30, 40, 4), 255, np.uint8)
    gimp[10:20, 5:35, 3] = 0
    other = np.zeros((8, 9, 1), np.uint8)
    with Client(daemon.endpoint, timeout=10) as c:
        put = c.call("contour_put", {"source": "gimp", "name": "sketch.xcf"}, [("image", gimp)])
        assert put.result["stored"]["width"] == 40
        c.call("contour_put", {"source": "cli"}, [("image", other)])
        latest = c.call("contour_get")
        assert latest.result["source"] == "cli"
        np.testing.assert_array_equal(latest.buffers["image"], other)
        mine = c.call("contour_get", {"source": "gimp"})
        assert mine.result["name"] == "sketch.xcf"
        np.testing.assert_array_equal(mine.buffers["image"], gimp)
        meta = c.call("contour_get", {"source": "gimp", "meta_only": True})
        assert meta.buffers == {} and meta.result["height"] == 30
        listed = c.call("settings_get").result["contours"]
        assert [s["source"] for s in listed][:2] == ["cli", "gimp"]


def test_applet_contour_bad_input(fresh_daemon) -> None:
    with Client(fresh_daemon.endpoint, timeout=10) as c:
        with pytest.raises(DHIError, match="holds no contour image from any client"):
            c.call("contour_get")
        with pytest.raises(DHIError, match='needs a buffer named "image"'):
            c.call("contour_put", {"source": "gimp"})
        with pytest.raises(DHIError, match='argument "source" must be'):
            c.call("contour_put", {"source": "a b"}, [("image", np.zeros((2, 2, 1), np.uint8))])
        with pytest.raises(DHIError, match="must be uint8"):
            c.call("contour_put", {}, [("image", np.zeros((2, 2, 1), np.float32))])
        with pytest.raises(DHIError, match='from source "nobody"'):
            c.call("contour_get", {"source": "nobody"})


def test_applet_contour_store_keeps_at_most_eight_sources(fresh_daemon) -> None:
    img = np.zeros((2, 2, 1), np.uint8)
    with Client(fresh_daemon.endpoint, timeout=10) as c:
        for i in range(10):
            c.call("contour_put", {"source": f"s{i}"}, [("image", img)])
        sources = [s["source"] for s in c.call("settings_get").result["contours"]]
    assert sources == [f"s{i}" for i in range(9, 1, -1)]
