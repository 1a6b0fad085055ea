"""The GIMP plug-in's client (gimp_plugin/dhi/dhi_client.py) and studio mode: CURVE through
pyzmq against a real CURVE daemon, keys from the shared client config, and the pure-Python
ZMTP fallback refusing what it cannot secure. Remote endpoints here are TEST-NET-1
addresses (192.0.2.0/24, never this machine's): the refusals happen before any connection."""

from __future__ import annotations

import os

import numpy as np
import pytest
from studio_harness import isolate_client_config, start_curve_daemon

from daemon import security
from gimp_plugin.dhi.dhi_client import (
    Buffer,
    Client,
    DaemonError,
    HandshakeRefused,
    KeyConfigError,
    configured_key_paths,
    is_loopback,
)

REMOTE = "tcp://192.0.2.1:5555"


@pytest.fixture(autouse=True)
def no_user_config(monkeypatch, tmp_path):
    isolate_client_config(monkeypatch, tmp_path)


@pytest.fixture(scope="module")
def curve_daemon(tmp_path_factory):
    from daemon_harness import stop_daemon

    d = start_curve_daemon(tmp_path_factory.mktemp("gimp-curve"))
    yield d
    stop_daemon(d)


def curve_client(d, **kw) -> Client:
    k = d.keys
    return Client(
        d.endpoint,
        transport="pyzmq",
        server_key=str(k.server_public),
        client_key=str(k.client_secret),
        **kw,
    )


def test_plugin_round_trips_over_curve(curve_daemon):
    data = np.random.default_rng(1).integers(0, 255, (64, 48, 4), dtype=np.uint8)
    with curve_client(curve_daemon) as c:
        assert c.connect()["protocol"] == 1
        reply = c.call("echo", {"x": 1}, [Buffer("image", "uint8", data.shape, data.tobytes())])
        assert reply.buffers["image"].data == data.tobytes()
        assert c.call("info").result["curve"] is True


def test_plugin_server_key_as_z85_text(curve_daemon):
    k = curve_daemon.keys
    z85 = security.load_public(k.server_public).decode()
    with Client(
        curve_daemon.endpoint, transport="pyzmq", server_key=z85, client_key=str(k.client_secret)
    ) as c:
        assert c.connect()["protocol"] == 1


def test_plugin_keys_come_from_the_shared_config(curve_daemon, tmp_path, monkeypatch):
    k = curve_daemon.keys
    cfg = tmp_path / "client.toml"
    cfg.write_text(f'server_key = "{k.server_public}"\nclient_key = "{k.client_secret}"\n')
    monkeypatch.setenv("DHI_CLIENT_CONFIG", str(cfg))
    assert configured_key_paths() == (str(k.server_public), str(k.client_secret))
    monkeypatch.setenv("DHI_CLIENT_KEY", "/elsewhere/me.key_secret")  # the environment wins
    assert configured_key_paths() == (str(k.server_public), "/elsewhere/me.key_secret")
    monkeypatch.delenv("DHI_CLIENT_KEY")
    # Config keys are for remote daemons; this loopback one wants CURVE all the same, so
    # hand the parsed config over explicitly (the netns test covers a real remote daemon).
    server_key, client_key = configured_key_paths()
    with Client(
        curve_daemon.endpoint, transport="pyzmq", server_key=server_key, client_key=client_key
    ) as c:
        assert c.connect()["protocol"] == 1


def test_plugin_unknown_key_is_refused_at_the_handshake(curve_daemon, tmp_path):
    _, stranger = security.new_keypair(tmp_path, "mallory")
    k = curve_daemon.keys
    with (
        Client(
            curve_daemon.endpoint,
            transport="pyzmq",
            server_key=str(k.server_public),
            client_key=str(stranger),
            connect_timeout=3.0,
        ) as c,
        pytest.raises(HandshakeRefused) as err,
    ):
        c.connect()
    assert "not authorised" in err.value.message and "dhi keys authorise" in err.value.message


def test_plugin_wrong_server_key_and_no_keys_are_named(curve_daemon, tmp_path):
    other, _ = security.new_keypair(tmp_path, "other-server")
    k = curve_daemon.keys
    with (
        Client(
            curve_daemon.endpoint,
            transport="pyzmq",
            server_key=str(other),
            client_key=str(k.client_secret),
            connect_timeout=2.0,
        ) as c,
        pytest.raises(DaemonError) as err,
    ):
        c.connect()
    assert "server key" in err.value.message, err.value.message
    # A plug-in without keys, at a CURVE daemon: told that it needs keys and where to set them.
    with (
        Client(curve_daemon.endpoint, transport="pyzmq", connect_timeout=2.0) as c,
        pytest.raises(DaemonError) as err,
    ):
        c.connect()
    assert "requires CURVE keys" in err.value.message and "DHI_SERVER_KEY" in err.value.message


def test_plugin_remote_endpoint_without_keys_is_refused_before_connecting():
    with pytest.raises(KeyConfigError) as err:
        Client(REMOTE, transport="pyzmq").connect()
    msg = err.value.message
    assert err.value.code == "config" and "not a loopback address" in msg
    assert "DHI_SERVER_KEY" in msg and "dhi keys new" in msg and "client.toml" in msg


def test_plugin_bad_key_files_are_clear_errors(tmp_path):
    server_pub, _ = security.new_keypair(tmp_path, "server")
    pub, sec = security.new_keypair(tmp_path, "alice")
    tampered = tmp_path / "tampered.key_secret"
    text = sec.read_text()
    secret_line = next(ln for ln in text.splitlines() if "secret-key" in ln)
    tampered.write_text(text.replace(secret_line, secret_line[:-3] + 'xx"'))
    os.chmod(tampered, 0o600)
    cases = {
        str(tmp_path / "missing.key_secret"): "does not exist",
        str(pub): "only a public key",
        str(tampered): "corrupt",
    }
    for client_key, needle in cases.items():
        with pytest.raises(KeyConfigError) as err:
            Client(
                REMOTE, transport="pyzmq", server_key=str(server_pub), client_key=client_key
            )._curve_keys()
        assert needle in err.value.message, (client_key, err.value.message)
    with pytest.raises(KeyConfigError) as err:  # only one of the two keys
        Client(REMOTE, transport="pyzmq", server_key=str(server_pub))._curve_keys()
    assert "client_key" in err.value.message
    os.chmod(sec, 0o644)  # a secret readable by others still works, with a warning
    c = Client(REMOTE, transport="pyzmq", server_key=str(server_pub), client_key=str(sec))
    assert c._curve_keys() is not None and "chmod 600" in c.key_warnings[0]


def test_zmtp_fallback_refuses_remote_endpoints_with_the_reason_and_the_fix(tmp_path):
    with pytest.raises(KeyConfigError) as err:
        Client(REMOTE, transport="zmtp").connect()
    msg = err.value.message
    assert "192.0.2.1" in msg and "not a loopback address" in msg
    assert "cannot do CURVE" in msg and "no crypto library" in msg  # why
    assert "pyzmq" in msg and "python3-zmq" in msg  # how to fix it
    # Keys do not help the fallback: it still refuses rather than send in the clear.
    pub, sec = security.new_keypair(tmp_path, "alice")
    with pytest.raises(KeyConfigError) as err:
        Client(
            "tcp://127.0.0.1:5555", transport="zmtp", server_key=str(pub), client_key=str(sec)
        ).connect()
    assert "CURVE keys were given" in err.value.message


@pytest.mark.parametrize(
    ("endpoint", "local"),
    [
        ("tcp://127.0.0.1:5555", True),
        ("tcp://localhost:5555", True),
        ("tcp://[::1]:5555", True),
        ("ipc:///tmp/dhi.sock", True),
        ("tcp://192.0.2.1:5555", False),
        ("tcp://studio.example:5555", False),
        ("tcp://[2001:db8::1]:5555", False),
    ],
)
def test_plugin_loopback_detection_matches_the_daemon(endpoint, local):
    assert is_loopback(endpoint) is local is security.is_loopback(endpoint)
