"""A second machine hatches through a CURVE-secured daemon.

The "second machine" is a network namespace this test creates, joined to the host by a
veth pair with addresses from a private /30 the test picks (unused on this machine). The
daemon binds only the host end of the pair, so all traffic stays between the namespace and
the daemon, never on the machine's real network. Needs root (CAP_NET_ADMIN) and `ip`.
"""

from __future__ import annotations

import ipaddress
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from studio_harness import ROOT, make_keys

from daemon import security, weights

pytestmark = pytest.mark.slow

CLIENT = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from daemon.client import Client, DHIError
    out = {}
    try:
        with Client(sys.argv[1], timeout=180, connect_timeout=float(sys.argv[2])) as c:
            out["ping"] = c.ping()
            models = {m["name"]: m["available"] for m in c.info()["models"]}
            img = np.full((128, 128, 3), 255, np.uint8)
            img[32:96, 32] = img[32:96, 96] = img[32, 32:96] = img[96, 32:97] = 0
            if models.get("hatch_dm"):
                r = c.call("hatch", {"azimuth": 45, "elevation": 40}, [("image", img)])
                out["op"], out["shape"] = "hatch", list(r.buffers["layer"].shape)
            else:
                r = c.call("bench_net", {"seed": 1}, [("image", img)])
                out["op"], out["shape"] = "bench_net", list(r.buffers["response"].shape)
    except DHIError as exc:
        out["error"] = {"code": exc.code, "message": exc.message}
    print(json.dumps(out))
    """
)


# The GIMP plug-in's own client (standard library + pyzmq, no numpy), keys from its config.
PLUGIN_CLIENT = textwrap.dedent(
    """
    import json, sys
    from gimp_plugin.dhi.dhi_client import Buffer, Client, DaemonError
    out = {}
    for transport in ("pyzmq", "zmtp"):
        try:
            with Client(sys.argv[1], transport=transport, connect_timeout=30) as c:
                out[transport] = {"ping": c.connect()}
                grey = bytearray(b"\\xff" * (128 * 128))
                for i in range(32, 97):
                    grey[32 * 128 + i] = grey[96 * 128 + i] = 0
                    grey[i * 128 + 32] = grey[i * 128 + 96] = 0
                img = Buffer("image", "uint8", (128, 128, 1), bytes(grey))
                models = {m["name"]: m["available"] for m in c.call("info").result["models"]}
                if models.get("hatch_dm"):
                    r = c.call("hatch", {"azimuth": 45, "elevation": 40}, [img])
                    out[transport]["shape"] = list(r.buffers["layer"].shape)
        except DaemonError as exc:
            out[transport] = {"error": {"code": exc.code, "message": exc.message}}
    print(json.dumps(out))
    """
)


def sh(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, check=check, timeout=60)


def free_slash30() -> tuple[str, str]:
    """Host and namespace addresses of a 10.253.x.y/30 that no route here overlaps."""
    used = []
    for line in sh("ip", "-4", "route", "show", "table", "all").stdout.splitlines():
        word = line.split()[0] if line.split() else ""
        if word in ("local", "broadcast"):
            word = line.split()[1]
        try:
            used.append(ipaddress.ip_network(word, strict=False))
        except ValueError:
            continue
    for net in ipaddress.ip_network("10.253.0.0/16").subnets(new_prefix=30):
        if not any(net.overlaps(u) for u in used if u.prefixlen > 0):
            hosts = list(net.hosts())
            return str(hosts[0]), str(hosts[1])
    pytest.skip("no free /30 in 10.253.0.0/16 for the test network")


@pytest.fixture
def netns():
    if shutil.which("ip") is None:
        pytest.skip("`ip` (iproute2) is not installed")
    tag = f"{os.getpid() % 100000}"
    ns, host_if, ns_if = f"dhi-test-{tag}", f"dhiv{tag}h", f"dhiv{tag}n"
    made = sh("ip", "netns", "add", ns, check=False)
    if made.returncode != 0:
        pytest.skip(f"`ip netns add` is not permitted here: {made.stderr.strip()}")
    try:
        host_ip, ns_ip = free_slash30()
        for cmd in (
            ["ip", "link", "add", host_if, "type", "veth", "peer", "name", ns_if],
            ["ip", "link", "set", ns_if, "netns", ns],
            ["ip", "addr", "add", f"{host_ip}/30", "dev", host_if],
            ["ip", "link", "set", host_if, "up"],
            ["ip", "netns", "exec", ns, "ip", "addr", "add", f"{ns_ip}/30", "dev", ns_if],
            ["ip", "netns", "exec", ns, "ip", "link", "set", ns_if, "up"],
            ["ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up"],
        ):
            r = sh(*cmd, check=False)
            if r.returncode != 0:
                pytest.skip(f"cannot build the test network ({' '.join(cmd)}): {r.stderr.strip()}")
        yield ns, host_ip, ns_ip
    finally:
        sh("ip", "link", "del", host_if, check=False)
        sh("ip", "netns", "del", ns, check=False)


def run_in_ns(
    ns: str,
    endpoint: str,
    env: dict[str, str],
    tmp: Path,
    wait: float = 30,
    client: str = CLIENT,
) -> dict:
    script = tmp / "ns_client.py"
    script.write_text(client)
    proc = subprocess.run(
        ["ip", "netns", "exec", ns, sys.executable, str(script), endpoint, str(wait)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT), **env},
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_client_in_a_network_namespace_hatches_over_curve(netns, tmp_path):
    from daemon_harness import free_port, start_daemon, stop_daemon

    ns, host_ip, ns_ip = netns
    keys = make_keys(tmp_path)
    endpoint = f"tcp://{host_ip}:{free_port()}"
    d = start_daemon(tmp_path, "--curve-dir", str(keys.curve_dir), endpoint=endpoint)
    try:
        # The client takes its keys from its config (environment), as an artist's would.
        config = {
            "DHI_SERVER_KEY": str(keys.server_public),
            "DHI_CLIENT_KEY": str(keys.client_secret),
            "DHI_CLIENT_CONFIG": str(tmp_path / "none.toml"),
        }
        out = run_in_ns(ns, endpoint, config, tmp_path)
        assert "error" not in out, out
        assert out["ping"]["protocol"] == 1
        assert out["shape"][:2] == [128, 128], out
        if (weights.WEIGHTS_DIR / "hatch_dm.pt").exists():  # the shipped model: really hatch
            assert out["op"] == "hatch" and out["shape"] == [128, 128, 4], out

        # The GIMP plug-in on that "machine": CURVE through pyzmq with the same config;
        # its pure-Python fallback refuses the remote endpoint, saying why.
        out = run_in_ns(ns, endpoint, config, tmp_path, client=PLUGIN_CLIENT)
        assert out["pyzmq"]["ping"]["protocol"] == 1, out
        if (weights.WEIGHTS_DIR / "hatch_dm.pt").exists():
            assert out["pyzmq"]["shape"] == [128, 128, 4], out
        refusal = out["zmtp"]["error"]
        assert refusal["code"] == "config" and "cannot do CURVE" in refusal["message"], out

        # An unknown key from the same "machine" is refused at the handshake and logged.
        _, stranger = security.new_keypair(tmp_path / "stranger", "mallory")
        out = run_in_ns(ns, endpoint, {**config, "DHI_CLIENT_KEY": str(stranger)}, tmp_path, 3)
        assert out["error"]["code"] == "unavailable" and "not authorised" in out["error"]["message"]
        rejected = [ln for ln in d.log().splitlines() if "rejected peer" in ln]
        assert any(f'"peer": "{ns_ip}"' in ln for ln in rejected), rejected
    finally:
        stop_daemon(d)
