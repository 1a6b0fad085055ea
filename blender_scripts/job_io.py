"""How a script run inside Blender talks to its host process (no bpy here).

The host writes a JSON job file and runs `blender -b -P SCRIPT -- JOB.json`; the script
answers with one `PREFIX {json}` line per event on stdout, and any failure becomes an
`error` event the host prints plainly. Blender's own teardown is slow and prints noise,
so the script leaves with `os._exit` once the events are flushed.
"""

from __future__ import annotations

import json
import os
import sys
import traceback
from collections.abc import Callable
from typing import NoReturn


class JobChannel:
    def __init__(self, prefix: str, script: str) -> None:
        self.prefix = prefix
        self.script = script

    def emit(self, event: dict) -> None:
        sys.stdout.write(f"{self.prefix} " + json.dumps(event) + "\n")
        sys.stdout.flush()

    def main(self, run: Callable[[dict], None]) -> NoReturn:
        """Read the job named after `--`, run it, report any error, and leave Blender."""
        argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else []
        code = 0
        if len(argv) != 1:
            self.emit(
                {"event": "error", "message": f"usage: blender -b -P {self.script} -- JOB.json"}
            )
            code = 2
        else:
            try:
                with open(argv[0], encoding="utf-8") as f:
                    run(json.load(f))
            except Exception as exc:  # noqa: BLE001 - report to the host, which prints it plainly
                self.emit(
                    {
                        "event": "error",
                        "message": f"{type(exc).__name__}: {exc}",
                        "trace": traceback.format_exc(),
                    }
                )
                code = 1
        sys.stdout.flush()
        os._exit(code)  # skip Blender's slow teardown; the host only needs the events
