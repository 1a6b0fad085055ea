"""Demo step: the GIMP plug-in in real, headless GIMP 3 on the bundled cube drawing.

Runs only where GIMP 3 is installed (`bash scripts/setup-gimp.sh`); elsewhere it says
how to get it and writes nothing. The daemon runs in this process on a loopback port.
"""

from __future__ import annotations

import threading
from pathlib import Path

from daemon.server import Server
from gimp_plugin.headless import GimpSession, bundled_or_sample_drawing, find_gimp


def demo(out: Path) -> list[Path]:
    from gimp_plugin.screenshots import results

    gimp, why = find_gimp()
    if gimp is None:
        print(f"   skipped: {why}")
        return []
    server = Server("tcp://127.0.0.1:*", workers=2)
    endpoint = server.bind()
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        hatch = any(m["name"] == "hatch_dm" and m["available"] for m in server.describe()["models"])
        with GimpSession(gimp, endpoint, transport="zmtp") as session:
            session.put("drawing.png", bundled_or_sample_drawing())
            folder = out / "gimp"
            folder.mkdir(parents=True, exist_ok=True)
            written = results(session, folder, hatch)
    finally:
        server.stop()
        thread.join(10)
    print(f"   GIMP 3 ({gimp.describe()}) ran Filters ▸ DHI ▸ Vectorise to paths and Hatch…")
    if not written:
        raise RuntimeError("the plug-in produced nothing in GIMP; run `pytest -m slow tests/gimp`")
    return written
