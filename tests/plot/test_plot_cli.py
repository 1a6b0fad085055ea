"""The plotting commands, run in-process: outputs, and a clear error for every bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from daemon.plot.cli import main

SAMPLES = Path(__file__).resolve().parents[2] / "samples" / "plot"
HOUSE = str(SAMPLES / "house.graph.json")


@pytest.fixture(autouse=True)
def _state(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DHI_STATE_DIR", str(tmp_path / "state"))
    monkeypatch.setenv("DHI_PROFILES", str(tmp_path / "profiles"))


def test_profiles_lists_the_bundled_ones(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["profiles"]) == 0
    out = capsys.readouterr().out
    for name in ("seed-cnc", "grbl-servo", "grbl-z", "dobot-svg"):
        assert name in out
    assert main(["profiles", "--show", "seed-cnc"]) == 0
    assert "z_up = -5.0" in capsys.readouterr().out


def test_gcode_svg_and_preview_are_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    g, s, png = tmp_path / "h.gcode", tmp_path / "h.svg", tmp_path / "h.png"
    assert main(["gcode", HOUSE, "-o", str(g), "--profile", "seed-cnc", "--stats"]) == 0
    err = capsys.readouterr().err
    assert "before:" in err and "after:" in err and "estimated time" in err
    assert g.read_text().splitlines()[1] == "G21 G90 G94 G17"
    assert main(["svg", HOUSE, "-o", str(s)]) == 0
    assert 'width="64mm"' in s.read_text()
    assert main(["plot-preview", HOUSE, "-o", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _write(tmp_path: Path, name: str, text: str) -> str:
    p = tmp_path / name
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize(
    ("name", "text", "extra", "message"),
    [
        ("notes.txt", "shopping list: eggs", [], "not a drawing DHI can read"),
        ("empty.json", '{"width": 9, "height": 9, "vertices": [], "edges": []}', [], "empty"),
        (
            "nan.json",
            '{"width": 9, "height": 9, "vertices": [[0, 0], [NaN, 1]], "edges": [[0, 1]]}',
            [],
            "NaN",
        ),  # fmt: skip
        (
            "big.svg",
            '<svg xmlns="http://www.w3.org/2000/svg" width="200mm" height="200mm" viewBox="0 0 200 200"><line x1="0" y1="0" x2="190" y2="190"/></svg>',
            ["--profile", "seed-cnc"],
            "--fit",
        ),  # fmt: skip
        (
            "ok.json",
            '{"width": 9, "height": 9, "vertices": [[0, 0], [1, 1]], "edges": [[0, 1]]}',
            ["--profile", "nope"],
            "no profile named",
        ),  # fmt: skip
        (
            "ok2.json",
            '{"width": 9, "height": 9, "vertices": [[0, 0], [1, 1]], "edges": [[0, 1]]}',
            ["--merge", "-1"],
            "--merge",
        ),  # fmt: skip
    ],
)
def test_bad_inputs_exit_2_with_a_message(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    name: str,
    text: str,
    extra: list,
    message: str,
) -> None:
    path = _write(tmp_path, name, text)
    assert main(["gcode", path, "-o", str(tmp_path / "out.gcode"), *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dhi gcode: ") and message in err
    assert "Traceback" not in err
    assert not (tmp_path / "out.gcode").exists()


def test_fit_makes_a_big_drawing_plot(tmp_path: Path) -> None:
    svg = _write(
        tmp_path,
        "big.svg",
        '<svg xmlns="http://www.w3.org/2000/svg" width="200mm" height="200mm" '
        'viewBox="0 0 200 200"><line x1="0" y1="0" x2="190" y2="190"/></svg>',
    )
    assert (
        main(["gcode", svg, "-o", str(tmp_path / "o.gcode"), "--profile", "seed-cnc", "--fit"]) == 0
    )


def test_plot_errors_are_messages_not_tracebacks(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plot", HOUSE, "--port", "/dev/ttyNOSUCH0", "-q"]) == 1
    assert "no serial port at /dev/ttyNOSUCH0" in capsys.readouterr().err
    assert (
        main(["plot", HOUSE, "--port", "fakegrbl://?silent=1", "--banner-timeout", "0.5", "-q"])
        == 1
    )
    assert "no GRBL banner" in capsys.readouterr().err
    assert main(["plot", HOUSE, "--port", "fakegrbl://?speed=0", "--resume", "-q"]) == 1
    assert "nothing to resume" in capsys.readouterr().err
    assert (
        main(["plot", HOUSE, "--port", "fakegrbl://?speed=0", "-q", "--profile", "dobot-svg"]) == 2
    )


def test_plot_through_the_emulator(capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        main(["plot", HOUSE, "--port", "fakegrbl://?speed=0", "-q", "--profile", "seed-cnc"]) == 0
    )
    assert "plotted" in capsys.readouterr().out
    assert json.loads((SAMPLES / "house.graph.json").read_text())["width"] == 512
