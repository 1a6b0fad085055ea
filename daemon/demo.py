"""`make demo`: run DHI's jobs on the bundled sample drawings and list what was written.

Each feature adds a step: a module exposing `demo(out: Path) -> list[Path]`.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path

SAMPLES = Path(__file__).resolve().parent.parent / "samples"

# Modules with a `demo(out)` step, run in this order. Each feature adds its own line.
STEPS: list[str] = [
    "daemon.demo_daemon",
    "daemon.plot.demo",
    "daemon.vector.demo",
    "daemon.hatch.demo",
    "gimp_plugin.demo",
]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("out"))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    failed = 0
    for name in STEPS:
        t0 = time.monotonic()
        print(f"== {name}", flush=True)
        try:
            files = importlib.import_module(name).demo(args.out)
        except Exception as exc:  # noqa: BLE001 - report every step, then fail at the end
            print(f"   FAILED: {type(exc).__name__}: {exc}", flush=True)
            failed += 1
            continue
        for f in files:
            print(f"   wrote {f}")
        print(f"   ({time.monotonic() - t0:.1f} s)")
        written += files
    print(
        f"\nDHI demo: {len(written)} files under {args.out}/"
        + (f", {failed} steps failed" if failed else "")
    )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
