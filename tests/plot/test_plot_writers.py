"""G-code and SVG writers, profiles and placement: real parsers, real consumers."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from plot_helpers import sketch

from daemon.plot.document import Document, DocumentError
from daemon.plot.pipeline import prepare
from daemon.plot.placement import Placement
from daemon.plot.profiles import ProfileError, list_profiles, load_profile
from daemon.plot.readers import read_gcode, read_path

SAMPLES = Path(__file__).resolve().parents[2] / "samples" / "plot"
GCODE_PROFILES = ("seed-cnc", "grbl-servo", "grbl-z")


def _house(profile: str):
    return prepare(read_path(SAMPLES / "house.graph.json"), load_profile(profile))


def test_bundled_profiles_load() -> None:
    names = {name: prof for name, _, prof in list_profiles()}
    for name in (*GCODE_PROFILES, "dobot-svg"):
        assert not isinstance(names[name], Exception), names[name]


@pytest.mark.parametrize("profile", GCODE_PROFILES)
def test_gcode_parses_fits_80_chars_and_sets_feed_before_g1(profile: str) -> None:
    parse_gcode_lines = pytest.importorskip("gcodeparser").parse_gcode_lines
    program = _house(profile).program()
    text = program.text()
    assert max(len(ln) for ln in text.splitlines()) <= 80
    parsed = list(parse_gcode_lines(text))
    assert len(parsed) > 50
    # The seed's bug: G01 with no feed rate since reset is error:22 on GRBL.
    first_g1 = next(i for i, ln in enumerate(program.lines) if re.match(r"G0?1\b", ln))
    assert any(re.search(r"\bF\d", ln) for ln in program.lines[: first_g1 + 1])
    assert program.lines[1].startswith("G21 G90")
    # Every move stays inside the machine's box.
    prof = load_profile(profile)
    xs = [ln.params["X"] for ln in parsed if "X" in ln.params]
    ys = [ln.params["Y"] for ln in parsed if "Y" in ln.params]
    lo = np.array(prof.origin)
    hi = lo + prof.box
    assert min(xs) >= lo[0] - 1e-9 and max(xs) <= hi[0] + 1e-9
    assert min(ys) >= lo[1] - 1e-9 and max(ys) <= hi[1] + 1e-9


def test_seed_profile_keeps_the_seeds_z_sign_explicitly() -> None:
    lines = _house("seed-cnc").program().lines
    assert "G0 Z-5" in lines and any(ln.startswith("G1 Z0") for ln in lines)
    assert load_profile("seed-cnc").pen["z_up"] == -5.0
    assert load_profile("grbl-z").pen["z_up"] > 0


def test_servo_profile_dwells_after_pen_moves() -> None:
    lines = _house("grbl-servo").program().lines
    for i, ln in enumerate(lines[:-1]):
        if ln.startswith("M3 S"):
            assert lines[i + 1].startswith("G4 P")


def test_gcode_round_trips_through_the_reader() -> None:
    prepared = _house("grbl-z")
    back = read_gcode(prepared.program().text())
    assert back.stroke_count == prepared.placed.stroke_count
    ink_a = sum(float(np.hypot(*np.diff(s, axis=0).T).sum()) for s in prepared.placed.strokes())
    ink_b = sum(float(np.hypot(*np.diff(s, axis=0).T).sum()) for s in back.strokes())
    assert ink_b == pytest.approx(ink_a, rel=1e-3)


def test_y_flip_is_about_the_box_not_the_drawing() -> None:
    prof = load_profile("grbl-z")
    stroke = np.array([[10.0, 5.0], [20.0, 5.0]])  # 5 mm below the page's top edge
    prepared = prepare(Document.from_strokes([stroke], 300, 200), prof)
    g1 = [ln for ln in prepared.program().lines if ln.startswith("G1 X")]
    assert g1 == ["G1 X20 Y195"]


def test_dobot_svg_is_64mm_with_mm_user_units_and_loads_in_vpype(tmp_path: Path) -> None:
    vpype = pytest.importorskip("vpype")
    prepared = _house("dobot-svg")
    text = prepared.svg()
    assert 'width="64mm" height="64mm" viewBox="0 0 64 64"' in text
    assert max(len(ln) for ln in text.splitlines()) <= 80
    assert text.count("<path") == prepared.placed.stroke_count
    out = tmp_path / "house.svg"
    out.write_text(text)
    lines, width, height = vpype.read_svg(str(out), quantization=0.05)
    assert len(lines) == prepared.placed.stroke_count
    assert width * 25.4 / 96 == pytest.approx(64, abs=1e-3)
    ink = sum(float(np.hypot(*np.diff(s, axis=0).T).sum()) for s in prepared.placed.strokes())
    assert lines.length() * 25.4 / 96 == pytest.approx(ink, rel=1e-3)


def test_outside_the_box_fails_unless_fit() -> None:
    prof = load_profile("seed-cnc")
    big = Document.from_strokes([np.array([[0.0, 0.0], [100.0, 80.0]])], 120, 90)
    with pytest.raises(DocumentError, match="outside .*--fit"):
        prepare(big, prof)
    fitted = prepare(big, prof, Placement(fit=True, margin=2.0))
    x0, y0, x1, y1 = fitted.placed.bounds()
    assert x0 >= 2 - 1e-9 and x1 <= 62 + 1e-9 and y0 >= 2 - 1e-9 and y1 <= 62 + 1e-9


def test_nan_coordinates_are_rejected_before_any_output() -> None:
    doc = Document.from_strokes([np.array([[0.0, 0.0], [np.nan, 1.0]])], 10, 10)
    with pytest.raises(DocumentError, match="NaN"):
        prepare(doc, load_profile("grbl-servo"))


def test_stats_count_home_legs_and_pen_time() -> None:
    prof = load_profile("grbl-servo")
    stroke = np.array([[10.0, 190.0], [20.0, 190.0]])  # page coords: 10 mm above the origin
    prepared = prepare(Document.from_strokes([stroke], 200, 200), prof)
    st = prepared.after
    assert st.pen_down_mm == pytest.approx(10)
    assert st.pen_up_mm == pytest.approx(np.hypot(10, 10) + np.hypot(20, 10))
    assert st.pen_s == pytest.approx(0.15 * 2 + 0.15)  # start lift + one down + one up
    assert st.draw_s > 10 / (3000 / 60)  # acceleration makes it slower than the feed alone


def test_optimisation_lowers_estimated_time_on_a_sketch() -> None:
    doc = Document.from_strokes(sketch(150, seed=5), 64, 64)
    prepared = prepare(doc, load_profile("seed-cnc"))
    assert prepared.after.pen_up_mm < 0.3 * prepared.before.pen_up_mm
    assert prepared.after.total_s < prepared.before.total_s


def test_user_profiles_extend_bundled_ones(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DHI_PROFILES", str(tmp_path))
    (tmp_path / "a3-servo.toml").write_text(
        'extends = "grbl-servo"\nname = "a3-servo"\nbox = [420.0, 297.0]\n[pen]\ns_down = 10\n'
    )
    prof = load_profile("a3-servo")
    assert prof.box == (420.0, 297.0) and prof.pen["s_down"] == 10 and prof.pen["s_up"] == 50
    assert "a3-servo" in {name for name, origin, _ in list_profiles() if origin == "user"}


@pytest.mark.parametrize(
    ("toml", "message"),
    [
        ('extends = "grbl-z"\ncolour = "red"\n', "unknown key"),
        ('extends = "grbl-z"\n[templates]\ndraw = "G1 X{x} Y{y} {nonsense}"\n', "unknown variable"),
        ('extends = "grbl-z"\n[templates]\ndraw = "G1 X{x} Y{y} (' + "x" * 80 + ')"\n', "80"),
        ('extends = "grbl-z"\nbox = [0, 10]\n', "positive"),
        ('extends = "nope"\n', "extends unknown"),
        ("name = [\n", "not valid TOML"),
    ],
)
def test_bad_profiles_name_the_problem(tmp_path: Path, toml: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    with pytest.raises(ProfileError, match=message):
        load_profile(str(path))


def test_unknown_profile_lists_known_ones() -> None:
    with pytest.raises(ProfileError, match="known: .*grbl-servo"):
        load_profile("no-such-machine")
