"""Demo step: start a real daemon on a private endpoint and record what it serves."""

from __future__ import annotations

import json
import tempfile
import threading
from pathlib import Path

from daemon.client import Client
from daemon.server import Server


def demo(out: Path) -> list[Path]:
    endpoint = f"ipc://{tempfile.mkdtemp(prefix='dhi-demo-')}/dhi.sock"
    server = Server(endpoint, workers=1)
    server.bind()
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        with Client(endpoint) as client:
            info = client.info()
    finally:
        server.stop()
        thread.join(10)
    path = out / "daemon_info.json"
    path.write_text(json.dumps(info, indent=2))
    print(f"   daemon {info['version']} serves: {', '.join(o['name'] for o in info['operations'])}")
    return [path]
