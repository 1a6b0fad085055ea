"""Machine profiles: TOML files that say how a drawing becomes G-code or SVG for one machine.

Bundled profiles live next to this module (``profiles/*.toml``); user profiles live in
``$DHI_PROFILES`` (a folder) or ``~/.config/dhi/profiles`` and may ``extends = "<name>"`` a
bundled one, overriding only what differs.  A user profile with a bundled name replaces it.
"""

from __future__ import annotations

import os
import string
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

BUNDLED = Path(__file__).resolve().parent / "profiles"
TEMPLATES = ("modal", "document_start", "document_end", "pen_up", "pen_down", "travel", "draw")
MAX_LINE = 80  # GRBL's LINE_BUFFER_SIZE: longer lines are error:11

_TOP = {"name", "description", "format", "units", "origin", "box", "flip_y", "home", "margin",
        "decimals", "extends", "motion", "pen", "templates", "svg"}  # fmt: skip
_MOTION = {"draw_feed", "travel_feed", "acceleration", "junction_deviation"}
_PEN = {"kind", "z_up", "z_down", "z_feed", "s_up", "s_down", "up_dwell", "down_dwell"}
_SVG = {"stroke", "stroke_width"}


class ProfileError(ValueError):
    """A profile is missing, malformed or renders bad G-code (the message names the key)."""


@dataclass
class Profile:
    name: str
    description: str
    format: str  # "gcode" or "svg"
    units: str  # "mm" or "in": the units G-code coordinates are written in
    origin: tuple[float, float]  # machine position (mm) of the box's corner
    box: tuple[float, float]  # drawing box (mm)
    flip_y: bool  # machine y points up: page y is flipped about the box height
    home: tuple[float, float]  # machine position (mm) where a plot starts and ends
    margin: float = 0.0
    decimals: int = 3
    draw_feed: float = 1000.0  # mm/min
    travel_feed: float = 3000.0  # mm/min, the rate G0 runs at
    acceleration: float = 200.0  # mm/s^2
    junction_deviation: float = 0.01  # mm, GRBL's $11
    pen: dict[str, Any] = field(default_factory=dict)
    templates: dict[str, str] = field(default_factory=dict)
    svg: dict[str, Any] = field(default_factory=dict)
    source: str = ""

    # ---- pen timing for the estimate ----------------------------------------------------

    @property
    def pen_kind(self) -> str:
        return str(self.pen.get("kind", "z"))

    def pen_up_seconds(self) -> float:
        t = float(self.pen.get("up_dwell", 0.0))
        if self.pen_kind == "z":  # G0 Z runs at the rapid rate
            t += abs(float(self.pen["z_up"]) - float(self.pen["z_down"])) / self.travel_feed * 60
        return t

    def pen_down_seconds(self) -> float:
        t = float(self.pen.get("down_dwell", 0.0))
        if self.pen_kind == "z":
            feed = float(self.pen.get("z_feed", self.travel_feed))
            t += abs(float(self.pen["z_up"]) - float(self.pen["z_down"])) / feed * 60
        return t

    # ---- templates ------------------------------------------------------------------------

    def variables(self) -> dict[str, str]:
        f = self.fmt
        out: dict[str, str] = {
            "name": self.name,
            "draw_feed": f(self.draw_feed / self.unit_scale, 1),
            "travel_feed": f(self.travel_feed / self.unit_scale, 1),
            "home_x": f(self.home[0] / self.unit_scale),
            "home_y": f(self.home[1] / self.unit_scale),
        }
        for key, value in self.pen.items():
            if key == "kind":
                continue
            if key in ("z_up", "z_down", "z_feed"):
                value = float(value) / self.unit_scale
            out[key] = f(float(value), 3) if isinstance(value, int | float) else str(value)
        return out

    @property
    def unit_scale(self) -> float:
        return 25.4 if self.units == "in" else 1.0

    def fmt(self, value: float, decimals: int | None = None) -> str:
        """Shortest fixed-point form: 12.5 not 12.500, 0 not -0.000."""
        d = self.decimals if decimals is None else decimals
        s = f"{value:.{d}f}".rstrip("0").rstrip(".") if d > 0 else f"{value:.0f}"
        return "0" if s in ("-0", "") else s

    def render(self, template: str, **extra: str) -> list[str]:
        """Lines of one template, with ``{pen_up}``-style references to other templates."""
        values = self.variables() | extra
        for other in TEMPLATES:
            if other != template and "{" + other + "}" in self.templates.get(template, ""):
                values[other] = "\n".join(self.render(other, **extra))
        text = self.templates.get(template, "").format(**values)
        return [ln.strip() for ln in text.splitlines() if ln.strip()]


def _as_pair(value: Any, key: str, where: str) -> tuple[float, float]:
    if (
        not isinstance(value, list)
        or len(value) != 2
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    ):
        raise ProfileError(f"{where}: {key} must be a pair of numbers like [25.0, 25.0]")
    return float(value[0]), float(value[1])


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _check_keys(table: dict[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ProfileError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")


def profile_from_dict(raw: dict[str, Any], where: str) -> Profile:
    _check_keys(raw, _TOP, where)
    _check_keys(raw.get("motion", {}), _MOTION, f"{where} [motion]")
    _check_keys(raw.get("pen", {}), _PEN, f"{where} [pen]")
    _check_keys(raw.get("templates", {}), set(TEMPLATES), f"{where} [templates]")
    _check_keys(raw.get("svg", {}), _SVG, f"{where} [svg]")
    for key in ("name", "format", "origin", "box"):
        if key not in raw:
            raise ProfileError(f"{where}: missing required key {key!r}")
    fmt = raw["format"]
    if fmt not in ("gcode", "svg"):
        raise ProfileError(f'{where}: format must be "gcode" or "svg", got {fmt!r}')
    units = raw.get("units", "mm")
    if units not in ("mm", "in"):
        raise ProfileError(f'{where}: units must be "mm" or "in", got {units!r}')
    motion = raw.get("motion", {})
    num: dict[str, float] = {}
    for key, default in (
        ("draw_feed", 1000.0),
        ("travel_feed", 3000.0),
        ("acceleration", 200.0),
        ("junction_deviation", 0.01),
    ):
        value = motion.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float) or value <= 0:
            raise ProfileError(f"{where} [motion]: {key} must be a positive number, got {value!r}")
        num[key] = float(value)
    pen = dict(raw.get("pen", {}))
    if pen.get("kind", "z") not in ("z", "servo", "none"):
        raise ProfileError(f'{where} [pen]: kind must be "z", "servo" or "none"')
    if pen.get("kind", "z") == "z" and fmt == "gcode":
        for key in ("z_up", "z_down"):
            if key not in pen:
                raise ProfileError(f"{where} [pen]: a Z pen needs {key}")
    for key in ("up_dwell", "down_dwell"):
        if float(pen.get(key, 0.0)) < 0:
            raise ProfileError(f"{where} [pen]: {key} is in seconds and must be >= 0")
    box = _as_pair(raw["box"], "box", where)
    if box[0] <= 0 or box[1] <= 0:
        raise ProfileError(f"{where}: box must be positive, got {list(box)}")
    origin = _as_pair(raw["origin"], "origin", where)
    prof = Profile(
        name=str(raw["name"]),
        description=str(raw.get("description", "")),
        format=fmt,
        units=units,
        origin=origin,
        box=box,
        flip_y=bool(raw.get("flip_y", True)),
        home=_as_pair(raw.get("home", list(origin)), "home", where),
        margin=float(raw.get("margin", 0.0)),
        decimals=int(raw.get("decimals", 3)),
        pen=pen,
        templates={k: str(v) for k, v in raw.get("templates", {}).items()},
        svg=dict(raw.get("svg", {})),
        source=where,
        **num,
    )
    if fmt == "gcode":
        _check_templates(prof, where)
    return prof


def _check_templates(prof: Profile, where: str) -> None:
    missing = [t for t in TEMPLATES if t not in prof.templates]
    if missing:
        raise ProfileError(f"{where} [templates]: missing {missing}")
    for t in ("travel", "draw"):
        fields = {f for _, f, _, _ in string.Formatter().parse(prof.templates[t]) if f}
        if not {"x", "y"} <= fields:
            raise ProfileError(f"{where} [templates]: {t} must use {{x}} and {{y}}")
    sample = {"x": prof.fmt(-1234.567), "y": prof.fmt(-1234.567)}
    for t in TEMPLATES:
        try:
            lines = prof.render(t, **sample)
        except (KeyError, IndexError, ValueError) as exc:
            raise ProfileError(
                f"{where} [templates]: {t} uses an unknown variable or bad braces ({exc}); "
                f"known: {sorted(prof.variables()) + ['x', 'y'] + list(TEMPLATES)}"
            ) from None
        for ln in lines:
            if len(ln) > MAX_LINE:
                raise ProfileError(
                    f"{where} [templates]: {t} renders a {len(ln)}-character line; GRBL accepts "
                    f"at most {MAX_LINE}: {ln[:40]}..."
                )


def user_dirs() -> list[Path]:
    env = os.environ.get("DHI_PROFILES")
    if env:
        return [Path(p) for p in env.split(os.pathsep) if p]
    return [Path.home() / ".config" / "dhi" / "profiles"]


def _raw_files() -> dict[str, tuple[Path, str]]:
    """name -> (file, origin) for bundled then user profiles (user ones win)."""
    found: dict[str, tuple[Path, str]] = {}
    for f in sorted(BUNDLED.glob("*.toml")):
        found[f.stem] = (f, "bundled")
    for d in user_dirs():
        if d.is_dir():
            for f in sorted(d.glob("*.toml")):
                found[f.stem] = (f, "user")
    return found


def _load_raw(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ProfileError(f"{path}: cannot read ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{path}: not valid TOML ({exc})") from None


def load_profile(name_or_path: str) -> Profile:
    """A profile by name (bundled or user) or by path to a .toml file."""
    files = _raw_files()
    path = Path(name_or_path)
    if name_or_path.endswith(".toml") or path.is_file():
        if not path.is_file():
            raise ProfileError(f"profile file {path} does not exist")
        raw, where = _load_raw(path), str(path)
    elif name_or_path in files:
        path = files[name_or_path][0]
        raw, where = _load_raw(path), str(path)
    else:
        raise ProfileError(
            f"no profile named {name_or_path!r}; known: {sorted(files)} "
            f"(add your own .toml to {user_dirs()[0]})"
        )
    seen = {path.resolve()}
    while "extends" in raw:
        base_name = raw.pop("extends")
        base = BUNDLED / f"{base_name}.toml"
        if base_name in files and files[base_name][0].resolve() not in seen:
            base = files[base_name][0]
        elif not base.is_file():
            raise ProfileError(f"{where}: extends unknown profile {base_name!r}")
        if base.resolve() in seen and base.parent != BUNDLED:
            raise ProfileError(f"{where}: profiles extend each other in a loop")
        seen.add(base.resolve())
        raw = _merge(_load_raw(base), raw)
    return profile_from_dict(raw, where)


def list_profiles() -> list[tuple[str, str, Profile | ProfileError]]:
    """(name, origin, profile or the error that loading it gave) for every profile."""
    out: list[tuple[str, str, Profile | ProfileError]] = []
    for name, (path, origin) in sorted(_raw_files().items()):
        try:
            out.append((name, origin, load_profile(str(path))))
        except ProfileError as exc:
            out.append((name, origin, exc))
    return out
