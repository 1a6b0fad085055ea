"""`dhi install-gimp-plugin` / `dhi uninstall-gimp-plugin` and the plug-in's config lookup."""

from __future__ import annotations

import json
import os
import signal
import stat
import sys
from pathlib import Path

import pytest

from daemon import gimp_install
from gimp_plugin.dhi import dhi_client

ROOT = Path(__file__).resolve().parents[2]


def dhi(capsys, *args: str) -> tuple[int, str, str]:
    """The real `dhi` entry point, in-process (a subprocess would re-import torch each time)."""
    from daemon.cli import main

    capsys.readouterr()
    code = main(list(args))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_install_layout_run_bit_and_config(tmp_path, capsys):
    gimp_dir = tmp_path / "GIMP" / "3.0"
    gimp_dir.mkdir(parents=True)
    code, out, err = dhi(
        capsys,
        "install-gimp-plugin",
        "--gimp-dir",
        str(gimp_dir),
        "--endpoint",
        "tcp://127.0.0.1:6001",
    )
    assert code == 0, err
    target = gimp_dir / "plug-ins" / "dhi"
    assert "Filters ▸ DHI" in out and str(target) in out
    for name in gimp_install.PLUGIN_FILES:
        assert (target / name).read_bytes() == (gimp_install.PLUGIN_SRC / name).read_bytes()
    mode = (target / "dhi.py").stat().st_mode
    assert mode & stat.S_IXUSR and mode & stat.S_IXOTH  # GIMP runs only executables
    assert not (target / "zmtp.py").stat().st_mode & stat.S_IXUSR
    config = json.loads((target / "dhi-config.json").read_text())
    assert config["endpoint"] == "tcp://127.0.0.1:6001"
    assert Path(config["install_dir"]) == ROOT
    # The plug-in reads the same file and can start this install's daemon.
    loaded = dhi_client.load_config(str(target))
    assert dhi_client.resolve_endpoint("", loaded) in (
        "tcp://127.0.0.1:6001",
        os.environ.get("DHI_ENDPOINT"),
    )
    cmd = dhi_client.daemon_command(loaded, "tcp://127.0.0.1:6001")
    assert cmd is not None and cmd[1:] == ["serve", "--bind", "tcp://127.0.0.1:6001"]

    # Installing again updates in place; uninstall removes only our folder.
    assert dhi(capsys, "install-gimp-plugin", "--gimp-dir", str(gimp_dir))[0] == 0
    (gimp_dir / "plug-ins" / "other").mkdir()
    code, out, _ = dhi(capsys, "uninstall-gimp-plugin", "--gimp-dir", str(gimp_dir))
    assert code == 0 and "removed" in out
    assert not target.exists() and (gimp_dir / "plug-ins" / "other").is_dir()
    code, out, _ = dhi(capsys, "uninstall-gimp-plugin", "--gimp-dir", str(gimp_dir))
    assert code == 0 and "nothing to remove" in out


def test_plug_ins_folder_may_be_given_directly(tmp_path):
    plug_ins = tmp_path / "plug-ins"
    plug_ins.mkdir()
    target = gimp_install.install(plug_ins, "tcp://127.0.0.1:5555")
    assert target == plug_ins / "dhi" and (target / "dhi.py").is_file()


def test_default_dir_follows_gimp3_directory(tmp_path, monkeypatch):
    monkeypatch.setenv("GIMP3_DIRECTORY", str(tmp_path / "profile"))
    assert gimp_install.default_user_dir() == tmp_path / "profile"
    monkeypatch.delenv("GIMP3_DIRECTORY")
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    if sys.platform.startswith("linux"):
        assert gimp_install.default_user_dir() == tmp_path / "xdg" / "GIMP" / "3.0"
        (tmp_path / "xdg" / "GIMP" / "3.2").mkdir(parents=True)
        assert gimp_install.default_user_dir() == tmp_path / "xdg" / "GIMP" / "3.2"


def test_bad_gimp_dirs_get_clear_errors(tmp_path, capsys):
    code, _, err = dhi(capsys, "install-gimp-plugin", "--gimp-dir", str(tmp_path / "nope"))
    assert code == 1 and "does not exist" in err and "Preferences" in err
    f = tmp_path / "file"
    f.write_text("x")
    code, _, err = dhi(capsys, "install-gimp-plugin", "--gimp-dir", str(f))
    assert code == 1 and "is a file" in err


def test_foreign_dhi_folder_is_left_alone(tmp_path):
    foreign = tmp_path / "plug-ins" / "dhi"
    foreign.mkdir(parents=True)
    (foreign / "dhi.py").write_text("print('someone else')\n")
    with pytest.raises(gimp_install.InstallError, match="not a DHI plug-in"):
        gimp_install.install(tmp_path, "tcp://127.0.0.1:5555")
    with pytest.raises(gimp_install.InstallError, match="left it alone"):
        gimp_install.uninstall(tmp_path)
    assert (foreign / "dhi.py").read_text() == "print('someone else')\n"


def test_endpoint_resolution_order(monkeypatch):
    monkeypatch.delenv("DHI_ENDPOINT", raising=False)
    assert dhi_client.resolve_endpoint("", {}) == dhi_client.DEFAULT_ENDPOINT
    assert dhi_client.resolve_endpoint("", {"endpoint": "tcp://127.0.0.1:1"}) == "tcp://127.0.0.1:1"
    monkeypatch.setenv("DHI_ENDPOINT", "tcp://127.0.0.1:2")
    assert dhi_client.resolve_endpoint("", {"endpoint": "tcp://127.0.0.1:1"}) == "tcp://127.0.0.1:2"
    assert dhi_client.resolve_endpoint(" tcp://127.0.0.1:3 ", {}) == "tcp://127.0.0.1:3"


def test_config_that_is_missing_or_corrupt_is_empty(tmp_path):
    assert dhi_client.load_config(str(tmp_path)) == {}
    (tmp_path / "dhi-config.json").write_text("{not json")
    assert dhi_client.load_config(str(tmp_path)) == {}
    assert dhi_client.daemon_command({"dhi_executable": "/no/such/dhi"}, "tcp://x:1") is None


@pytest.mark.slow
def test_start_daemon_from_config(tmp_path):
    """The plug-in's "start it for me": a detached `dhi serve` that answers, then stops."""
    from daemon_harness import free_port

    endpoint = f"tcp://127.0.0.1:{free_port()}"
    config = {"dhi_executable": gimp_install.dhi_executable(), "install_dir": str(ROOT)}
    if not config["dhi_executable"]:
        pytest.skip("no dhi executable in this environment")
    log = tmp_path / "daemon.log"
    info = dhi_client.start_daemon(config, endpoint, str(log), wait=60)
    try:
        assert info["protocol"] == 1
        with dhi_client.Client(endpoint, transport="zmtp") as c:
            assert c.call("ping").result["version"] == info["version"]
    finally:
        os.kill(info["pid"], signal.SIGTERM)  # the daemon we started, by its id
