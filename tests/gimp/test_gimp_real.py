"""The plug-in inside real, headless GIMP 3 against a real daemon on loopback (slow tier).

GIMP comes from `scripts/setup-gimp.sh` (Debian 13: apt; Debian 12: a trixie chroot).
The batch script (gimp_batch_checks.py) asserts the procedures exist, loads a drawing,
runs them, checks layers, offsets, content and paths, and prints `RESULT: N passed, N
failed`, which this test reads.
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import pytest
from daemon_harness import free_port

from gimp_plugin.dhi.dhi_client import Client
from gimp_plugin.headless import GimpSession, bundled_or_sample_drawing, find_gimp

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]


def features(endpoint: str) -> tuple[list[str], list[str]]:
    """(checks to run, why others are skipped) from what this daemon really offers."""
    with Client(endpoint, transport="zmtp") as c:
        info = c.call("info").result
    ops = {o["name"] for o in info["operations"]}
    models = {m["name"]: m for m in info.get("models", [])}
    run, skipped = [], []
    hatch_model = models.get("hatch_dm", {})
    if "hatch" in ops and hatch_model.get("available"):
        run.append("hatch")
    else:
        skipped.append(f"hatch: {hatch_model.get('reason') or 'no hatch op'}")
    for feature in ("vectorise", "export", "plot"):
        (run if feature in ops else skipped).append(
            feature if feature in ops else f"{feature}: no op"
        )
    return run, skipped


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_plugin_in_real_gimp(daemon):
    gimp, why = find_gimp()
    if gimp is None:
        if os.environ.get("CI"):
            pytest.fail(f"CI must run the real-GIMP test, but {why}")
        pytest.skip(why)
    checks, skipped = features(daemon.endpoint)
    with GimpSession(gimp, daemon.endpoint, transport="zmtp") as session:
        session.put("drawing.png", bundled_or_sample_drawing())
        t0 = time.monotonic()
        run = session.run(
            (HERE / "gimp_batch_checks.py").read_text(),
            timeout=300,
            env={
                "DHI_DEAD_ENDPOINT": f"tcp://127.0.0.1:{free_port()}",
                "DHI_CHECKS": ",".join(checks),
            },
        )
        elapsed = time.monotonic() - t0
        report = "\n".join(
            line for line in run.output.splitlines() if line.startswith(("PASS", "FAIL", "DATA"))
        )
        print(f"GIMP on {gimp.describe()}, {elapsed:.0f} s; checks {checks}; skipped {skipped}")
        print(report)
        assert run.passed is not None, f"no RESULT line; GIMP said:\n{run.tail(80)}"
        assert run.failed == 0, f"{run.failed} checks failed in GIMP:\n{report}\n{run.tail(40)}"
        assert run.passed >= 12
        if "vectorise" in checks:  # the photo layer's warning reached GIMP's messages
            assert "looks like a photo" in run.output, run.tail(40)
        if "hatch" in checks:  # and so did the inverted layer's
            assert "invert the layer" in run.output, run.tail(40)
        found = dict(re.findall(r"^DATA (\S+) (.*)$", run.output, re.M))
        if "plot" in checks:
            # The plug-in returned at once; the daemon still owns the plot and finishes it.
            job = found["plot_job"]
            with Client(daemon.endpoint, transport="zmtp") as c:
                deadline = time.monotonic() + 60
                while time.monotonic() < deadline:
                    plot = c.call("plot_status", {"id": job}).result["plot"]
                    if plot["ended"]:
                        break
                    time.sleep(0.5)
            assert plot["status"] == "done", plot
            assert plot["handed_over"] is True
