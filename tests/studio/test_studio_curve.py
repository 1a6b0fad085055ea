"""CURVE in studio mode: real keys, a real daemon, real handshakes on loopback."""

from __future__ import annotations

import os
import stat
import time

import numpy as np
import pytest
from studio_harness import isolate_client_config, make_keys, run_dhi, run_serve, start_curve_daemon

from daemon import security
from daemon.client import Client, ClientConfigError, DaemonUnavailable


@pytest.fixture(autouse=True)
def no_user_config(monkeypatch, tmp_path):
    isolate_client_config(monkeypatch, tmp_path)


@pytest.fixture(scope="module")
def curve_daemon(tmp_path_factory):
    from daemon_harness import stop_daemon

    d = start_curve_daemon(tmp_path_factory.mktemp("curve"))
    yield d
    stop_daemon(d)


def wait_for(d, needle: str, seconds: float = 5.0) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if needle in d.log():
            return True
        time.sleep(0.05)
    return False


def test_keys_cli_writes_private_secret_and_authorises(tmp_path):
    rc, out = run_dhi("keys", "new", "--out", str(tmp_path / "srv"))
    assert rc == 0, out
    secret = tmp_path / "srv" / "server.key_secret"
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    assert (tmp_path / "srv" / "authorised_clients").is_dir()
    rc, out = run_dhi("keys", "new", "--out", str(tmp_path / "me"), "--name", "bob")
    assert rc == 0, out
    rc, out = run_dhi("keys", "new", "--out", str(tmp_path / "me"), "--name", "bob")
    assert rc == 1 and "already exists" in out
    rc, out = run_dhi(
        "keys", "authorise", str(tmp_path / "me" / "bob.key"), "--curve-dir", str(tmp_path / "srv")
    )
    assert rc == 0, out
    assert (tmp_path / "srv" / "authorised_clients" / "bob.key").is_file()
    # The secret half is refused: it must never leave the client's machine.
    rc, out = run_dhi(
        "keys",
        "authorise",
        str(tmp_path / "me" / "bob.key_secret"),
        "--curve-dir",
        str(tmp_path / "srv"),
    )
    assert rc == 1 and "secret" in out


def test_authorised_client_round_trips(curve_daemon):
    k = curve_daemon.keys
    img = np.random.default_rng(1).integers(0, 255, (256, 256, 4), dtype=np.uint8)
    with Client(
        curve_daemon.endpoint, server_key=str(k.server_public), client_key=str(k.client_secret)
    ) as c:
        assert c.ping()["protocol"] == 1
        reply = c.call("echo", {"x": 1}, [("image", img)])
        assert np.array_equal(reply.buffers["image"], img)
        assert c.info()["curve"] is True


def test_plain_client_gets_nothing_from_a_curve_daemon(curve_daemon):
    with Client(curve_daemon.endpoint, connect_timeout=1.0) as c, pytest.raises(DaemonUnavailable):
        c.ping()


def test_unknown_key_is_rejected_and_logged(curve_daemon, tmp_path):
    stranger_pub, stranger_sec = security.new_keypair(tmp_path, "mallory")
    with (
        Client(
            curve_daemon.endpoint,
            server_key=str(curve_daemon.keys.server_public),
            client_key=str(stranger_sec),
            connect_timeout=2.0,
        ) as c,
        pytest.raises(DaemonUnavailable) as err,
    ):
        c.ping()
    assert "not authorised" in err.value.message and "dhi keys authorise" in err.value.message
    assert wait_for(curve_daemon, "rejected peer")
    z85 = security.load_public(stranger_pub).decode()
    lines = [ln for ln in curve_daemon.log().splitlines() if "rejected peer" in ln]
    assert any('"peer": "127.0.0.1"' in ln and z85 in ln for ln in lines), lines
    k = curve_daemon.keys
    with Client(
        curve_daemon.endpoint, server_key=str(k.server_public), client_key=str(k.client_secret)
    ) as c:
        assert c.stats()["security"]["rejected_handshakes"] >= 1


def test_authorising_takes_effect_without_restart(curve_daemon, tmp_path):
    pub, sec = security.new_keypair(tmp_path, "carol")
    k = curve_daemon.keys
    with (
        Client(
            curve_daemon.endpoint,
            server_key=str(k.server_public),
            client_key=str(sec),
            connect_timeout=1.0,
        ) as c,
        pytest.raises(DaemonUnavailable),
    ):
        c.ping()
    security.authorise(pub, k.curve_dir)
    with Client(curve_daemon.endpoint, server_key=str(k.server_public), client_key=str(sec)) as c:
        assert c.ping()["protocol"] == 1


def test_wrong_server_key_gives_a_clear_error(curve_daemon, tmp_path):
    other_pub, _ = security.new_keypair(tmp_path, "other-server")
    with (
        Client(
            curve_daemon.endpoint,
            server_key=str(other_pub),
            client_key=str(curve_daemon.keys.client_secret),
            connect_timeout=1.5,
        ) as c,
        pytest.raises(DaemonUnavailable) as err,
    ):
        c.ping()
    assert "server key" in err.value.message


def test_non_loopback_bind_without_keys_refuses_to_start(tmp_path):
    # 192.0.2.1 is TEST-NET-1 (never this machine's): even a bug could not expose a port.
    empty = tmp_path / "no-keys"
    rc, out = run_serve(
        "--bind", "tcp://192.0.2.1:5555", "--procs", "0", env={"DHI_CURVE_DIR": str(empty)}
    )
    assert rc == 2, out
    assert "not loopback" in out and f"dhi keys new --out {empty} --name server" in out
    assert "listening on" not in out
    # A key pair without an authorised-clients folder is refused too.
    security.new_keypair(empty, "server")
    rc, out = run_serve("--bind", "tcp://192.0.2.1:5555", "--curve-dir", str(empty))
    assert rc == 2 and "authorised-clients folder" in out, out


@pytest.mark.parametrize(
    ("endpoint", "local"),
    [
        ("tcp://127.0.0.1:5555", True),
        ("tcp://127.3.0.9:5555", True),
        ("tcp://localhost:5555", True),
        ("tcp://[::1]:5555", True),
        ("ipc:///tmp/dhi.sock", True),
        ("tcp://0.0.0.0:5555", False),
        ("tcp://*:5555", False),
        ("tcp://10.0.0.5:5555", False),
        ("tcp://studio.example:5555", False),
        ("tcp://eth0:5555", False),
    ],
)
def test_loopback_detection(endpoint, local):
    assert security.is_loopback(endpoint) is local


def tamper(path):
    text = path.read_text()
    start = text.index('secret-key = "') + len('secret-key = "')
    swapped = "A" if text[start + 5] != "A" else "B"
    path.write_text(text[: start + 5] + swapped + text[start + 6 :])


def test_tampered_server_key_refuses_to_start(tmp_path):
    keys = make_keys(tmp_path)
    tamper(keys.curve_dir / "server.key_secret")
    rc, out = run_serve(
        "--bind", "tcp://127.0.0.1:1", "--curve-dir", str(keys.curve_dir), "--procs", "0"
    )
    assert rc == 2 and "corrupt" in out and "server.key_secret" in out, out


def test_tampered_and_malformed_client_keys_are_clear_errors(tmp_path):
    keys = make_keys(tmp_path)
    tamper(keys.client_secret)
    with pytest.raises(ClientConfigError) as err:
        Client(
            "tcp://127.0.0.1:1",
            server_key=str(keys.server_public),
            client_key=str(keys.client_secret),
        )
    assert "corrupt" in err.value.message and str(keys.client_secret) in err.value.message
    bad = tmp_path / "short.key"
    bad.write_text('curve\n    public-key = "tooshort"\n')
    with pytest.raises(ClientConfigError) as err:
        Client("tcp://127.0.0.1:1", server_key=str(bad), client_key=str(keys.client_secret))
    assert "short.key" in err.value.message
    with pytest.raises(ClientConfigError) as err:
        Client("tcp://127.0.0.1:1", server_key=str(keys.server_public))
    assert "client_key" in err.value.message


def test_readable_secret_key_warns(tmp_path):
    pub, sec = security.new_keypair(tmp_path, "dave")
    os.chmod(sec, 0o644)
    rc, out = run_dhi("keys", "show", str(sec))
    assert rc == 0 and "readable by others" in out and f"chmod 600 {sec}" in out
    assert security.load_public(pub).decode() in out


def test_remote_endpoint_without_keys_is_refused_before_connecting():
    with pytest.raises(ClientConfigError) as err:
        Client("tcp://192.0.2.1:5555").ping()
    assert "DHI_SERVER_KEY" in err.value.message and "dhi keys new" in err.value.message


def test_keys_from_the_client_config_file(curve_daemon, tmp_path, monkeypatch):
    k = curve_daemon.keys
    cfg = tmp_path / "client.toml"
    cfg.write_text(f'server_key = "{k.server_public}"\nclient_key = "{k.client_secret}"\n')
    monkeypatch.setenv("DHI_CLIENT_CONFIG", str(cfg))
    # Config keys are for remote daemons; this loopback test daemon wants CURVE all the
    # same, so the keys are handed over explicitly from the parsed config.
    from daemon.client import configured_keys

    keys = configured_keys()
    assert keys is not None and keys.public == security.load_public(k.client_public)
