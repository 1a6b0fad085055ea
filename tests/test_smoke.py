from daemon.client import Client


def test_ping_round_trip(daemon):
    with Client(daemon.endpoint) as c:
        r = c.ping()
    assert r["protocol"] == 1
