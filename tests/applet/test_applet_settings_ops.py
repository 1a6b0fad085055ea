"""Settings and contour ops against a real daemon subprocess: round trip, persistence, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import start_daemon, stop_daemon

from daemon.client import Client, DHIError
from daemon.ops import Job
from daemon.protocol import BadInput
from daemon.settings_ops import (
    DEFAULTS,
    SettingsStore,
    config_dir,
    contour_get,
    contour_put,
    settings_get,
)


def test_applet_settings_round_trip_and_persistence(tmp_path: Path) -> None:
    cfg = tmp_path / "config"
    env = {"DHI_CONFIG_DIR": str(cfg)}
    d = start_daemon(tmp_path, env=env)
    try:
        with Client(d.endpoint, timeout=10) as c:
            first = c.call("settings_get").result
            assert first["settings"]["variant"] == "sp"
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
            before = c.call("settings_set", {"elevation": 90}).result
            assert before["settings"]["azimuth"] == 40.0 and before["settings"]["elevation"] == 90
            assert c.call("settings_get").result["settings"] == before["settings"]
    finally:
        stop_daemon(d)
    on_disk = json.loads((cfg / "settings.json").read_text())
    assert on_disk["settings"] == before["settings"]
    assert not list(cfg.glob(".settings-*"))  # no temp file left behind

    d = start_daemon(tmp_path, env=env)  # a new daemon process reads the same file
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


def test_applet_settings_store_file_handling(tmp_path: Path) -> None:
    cfg = tmp_path / "config"
    cfg.mkdir()
    (cfg / "settings.json").write_text('{"settings": {"elevation": 300, "azimuth": 10}')
    store = SettingsStore(cfg)
    snap = store.snapshot()
    assert "could not be read" in snap["warning"] and snap["settings"] == DEFAULTS
    store.update({"elevation": 20})
    assert "warning" not in store.snapshot()
    assert json.loads((cfg / "settings.json").read_text())["settings"]["elevation"] == 20
    # A stored value that no longer validates falls back to its default; the rest is kept.
    (cfg / "settings.json").write_text(
        json.dumps({"revision": 4, "settings": {"elevation": 300, "azimuth": 10, "seed": 5}})
    )
    store = SettingsStore(cfg)
    assert store.revision == 4
    assert store.settings == {**DEFAULTS, "azimuth": 10.0, "seed": 5}
    # A folder that cannot be written: kept in memory, and the reply says why.
    blocked = tmp_path / "blocked"
    blocked.write_text("a file where the config folder should be")
    store = SettingsStore(blocked / "dhi")
    store.update({"seed": 9})
    snap = store.snapshot()
    assert snap["settings"]["seed"] == 9 and snap["persisted"] is False
    assert "settings not saved" in snap["warning"]
    with pytest.raises(BadInput, match="elevation"):
        store.update({"elevation": 91})


def test_applet_config_dir_follows_the_environment(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.delenv("DHI_CONFIG_DIR", raising=False)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    assert config_dir() == tmp_path / "xdg" / "dhi"
    monkeypatch.setenv("DHI_CONFIG_DIR", str(tmp_path / "mine"))
    assert config_dir() == tmp_path / "mine"


def test_applet_contour_put_get_latest_and_per_source(daemon) -> None:
    gimp = np.full((30, 40, 4), 255, np.uint8)
    gimp[10:20, 5:35, 3] = 0
    other = np.zeros((8, 9, 1), np.uint8)
    with Client(daemon.endpoint, timeout=10) as c:
        put = c.call("contour_put", {"source": "t-gimp", "name": "sketch.xcf"}, [("image", gimp)])
        assert put.result["stored"]["width"] == 40
        c.call("contour_put", {"source": "t-cli"}, [("image", other)])
        latest = c.call("contour_get")
        assert latest.result["source"] == "t-cli"
        np.testing.assert_array_equal(latest.buffers["image"], other)
        mine = c.call("contour_get", {"source": "t-gimp"})
        assert mine.result["name"] == "sketch.xcf"
        np.testing.assert_array_equal(mine.buffers["image"], gimp)
        meta = c.call("contour_get", {"source": "t-gimp", "meta_only": True})
        assert meta.buffers == {} and meta.result["height"] == 30
        listed = c.call("settings_get").result["contours"]
        assert [s["source"] for s in listed][:2] == ["t-cli", "t-gimp"]


def test_applet_contour_bad_input(daemon) -> None:
    with Client(daemon.endpoint, timeout=10) as c:
        with pytest.raises(DHIError, match='needs a buffer named "image"'):
            c.call("contour_put", {"source": "gimp"})
        with pytest.raises(DHIError, match='argument "source" must be'):
            c.call("contour_put", {"source": "a b"}, [("image", np.zeros((2, 2, 1), np.uint8))])
        with pytest.raises(DHIError, match="must be uint8"):
            c.call("contour_put", {}, [("image", np.zeros((2, 2, 1), np.float32))])
        with pytest.raises(DHIError, match='no contour image from source "nobody"'):
            c.call("contour_get", {"source": "nobody"})


class _Daemon:
    """Just enough of a Server for calling the handlers in-process: its `state` dict."""

    def __init__(self) -> None:
        self.state: dict = {}


def test_applet_contour_store_empty_and_eviction() -> None:
    ctx = _Daemon()
    with pytest.raises(BadInput, match="holds no contour image from any client"):
        contour_get(Job("1", "contour_get", {}, {}, context=ctx))
    img = np.zeros((2, 2, 1), np.uint8)
    for i in range(10):
        contour_put(Job("p", "contour_put", {"source": f"s{i}"}, {"image": img}, context=ctx))
    sources = [
        s["source"]
        for s in settings_get(Job("g", "settings_get", {}, {}, context=ctx)).result["contours"]
    ]
    assert sources == [f"s{i}" for i in range(9, 1, -1)]  # at most 8, newest first
    # Sending again moves a source to the front.
    contour_put(Job("p", "contour_put", {"source": "s3"}, {"image": img}, context=ctx))
    assert contour_get(Job("g", "contour_get", {}, {}, context=ctx)).result["source"] == "s3"
