"""The plug-in must run in GIMP's own Python: the standard library and gi only (pyzmq optional)."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

PLUGIN = Path(__file__).resolve().parents[2] / "gimp_plugin" / "dhi"
FILES = ["dhi.py", "dhi_client.py", "zmtp.py", "pixels.py"]
SIBLINGS = {Path(f).stem for f in FILES}
ALLOWED = {"gi"} | SIBLINGS  # zmq and zstandard only inside a guarded import (see below)


def imports(path: Path) -> list[tuple[str, bool]]:
    """(top-level module, inside a try/except or a function) for every import in the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found: list[tuple[str, bool]] = []

    def visit(node: ast.AST, guarded: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = guarded or isinstance(child, ast.Try | ast.FunctionDef)
            if isinstance(child, ast.Import):
                found.extend((a.name.split(".")[0], guarded) for a in child.names)
            elif isinstance(child, ast.ImportFrom) and child.level == 0 and child.module:
                found.append((child.module.split(".")[0], guarded))
            visit(child, inner)

    visit(tree, False)
    return found


@pytest.mark.parametrize("name", FILES)
def test_only_stdlib_and_gi(name):
    for module, guarded in imports(PLUGIN / name):
        if module in sys.stdlib_module_names or module in ALLOWED or module == "__future__":
            continue
        assert module in ("zmq", "zstandard") and guarded, (
            f"{name} imports {module!r}, which GIMP's Python lacks"
        )


def test_entry_point_is_executable_python3():
    first = (PLUGIN / "dhi.py").read_text(encoding="utf-8").splitlines()[0]
    assert first == "#!/usr/bin/env python3"
    assert "Gimp.main(DhiPlugIn.__gtype__, sys.argv)" in (PLUGIN / "dhi.py").read_text()
