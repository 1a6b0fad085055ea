"""Settings shared by the Tk applet and the GIMP plug-in, and the last contour each client sent.

Operations
----------
``settings_get {}``
    -> ``{"settings": {...}, "revision": n, "boot": id, "persisted": bool, "path": str,
    "contours": [summary, ...]}``. Inline (answered on the socket loop), so it stays quick
    while hatching jobs fill the worker pool; the applet polls it as its heartbeat.
``settings_set {azimuth?, elevation?, texture?, variant?, seed?}``
    Validates every given field, merges them into the current settings, bumps ``revision`` and
    writes the file atomically. Returns the same object as ``settings_get``.
``contour_put {source?, name?}`` + buffer ``image``
    Keeps a copy of the image as the latest contour of ``source`` (default ``"default"``; the
    GIMP plug-in uses ``"gimp"``). At most ``MAX_SOURCES`` sources are kept; the oldest goes.
``contour_get {source?, meta_only?}``
    -> the most recent contour sent by *any* client, or by ``source`` when given, as buffer
    ``image`` with ``{source, name, width, height, channels, time, age_s}``.

Semantics: settings are daemon-wide (one artist, one daemon) and persist across restarts in
``$DHI_CONFIG_DIR/settings.json``, else ``$XDG_CONFIG_HOME/dhi/settings.json``, else
``~/.config/dhi/settings.json``. Contours live in memory only: a restarted daemon has none,
which ``boot`` (a new id per daemon process) lets clients notice.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from daemon.hatch.light import ELEVATION_RANGE
from daemon.ops import Job, Result, arg_bool, arg_str, image_buffer, register
from daemon.protocol import BadInput

log = logging.getLogger("dhi.settings")

SETTINGS_FILE = "settings.json"
FILE_VERSION = 1
VARIANTS = ("dm", "sp", "se")
MAX_SEED = 2**31 - 1
MAX_SOURCES = 8
_SOURCE_RE = re.compile(r"^[A-Za-z0-9._:@-]{1,64}$")

DEFAULTS: dict[str, Any] = {
    "azimuth": 135.0,
    "elevation": 40.0,
    "texture": "",  # "" = the hatch op's default set
    "variant": "sp",  # the hatch op's own default (daemon/hatch/ops.py PREFERRED_VARIANTS)
    "seed": 0,
}


def config_dir() -> Path:
    """Where settings live: $DHI_CONFIG_DIR, else the XDG config folder."""
    override = os.environ.get("DHI_CONFIG_DIR")
    if override:
        return Path(override)
    xdg = os.environ.get("XDG_CONFIG_HOME")
    base = Path(xdg) if xdg else Path.home() / ".config"
    return base / "dhi"


# ---- validation: shared with the applet, so both say the same thing ----------------------


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise BadInput(f'setting "{name}" must be a number of degrees, got {value!r}')
    value = float(value)
    if not math.isfinite(value):
        raise BadInput(f'setting "{name}" must be finite, got {value}')
    return value


def check_azimuth(value: Any) -> float:
    """Degrees, any finite value in [-360, 720], wrapped into [0, 360)."""
    az = _number("azimuth", value)
    if not -360.0 <= az <= 720.0:
        raise BadInput(
            f'setting "azimuth" must be between -360 and 720 degrees (it is wrapped into '
            f"[0, 360)), got {az:g}"
        )
    return az % 360.0


def check_elevation(value: Any) -> float:
    el = _number("elevation", value)
    lo, hi = ELEVATION_RANGE  # the one light convention, daemon/hatch/light.py
    if not lo <= el <= hi:
        raise BadInput(
            f'setting "elevation" must be between {lo:g} (horizon) and {hi:g} (overhead) '
            f"degrees, got {el:g}"
        )
    return el


def check_texture(value: Any) -> str:
    if not isinstance(value, str) or len(value) > 4096 or "\x00" in value:
        raise BadInput(
            'setting "texture" must be a bundled texture set name or a folder path '
            "(a string of at most 4096 characters)"
        )
    return value


def check_variant(value: Any) -> str:
    if not isinstance(value, str) or value.lower() not in VARIANTS:
        raise BadInput(f'setting "variant" must be one of {list(VARIANTS)}, got {value!r}')
    return value.lower()


def check_seed(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_SEED:
        raise BadInput(f'setting "seed" must be an integer in [0, {MAX_SEED}], got {value!r}')
    return value


CHECKS = {
    "azimuth": check_azimuth,
    "elevation": check_elevation,
    "texture": check_texture,
    "variant": check_variant,
    "seed": check_seed,
}


def validate(partial: dict[str, Any]) -> dict[str, Any]:
    """Check and normalise some settings; unknown names are an error, not silently dropped."""
    if not isinstance(partial, dict):
        raise BadInput("settings must be a JSON object")
    unknown = sorted(set(partial) - set(CHECKS))
    if unknown:
        raise BadInput(f"unknown setting(s) {unknown}; known: {sorted(CHECKS)}")
    return {key: CHECKS[key](value) for key, value in partial.items()}


# ---- the persisted store ------------------------------------------------------------------


class SettingsStore:
    """Daemon-wide settings, written atomically (temp file + rename) on every change."""

    def __init__(self, folder: Path | None = None) -> None:
        self.path = (folder or config_dir()) / SETTINGS_FILE
        self.boot = uuid.uuid4().hex[:16]
        self._lock = threading.Lock()
        self.settings: dict[str, Any] = dict(DEFAULTS)
        self.revision = 0
        self.persisted = False
        self.problem = ""
        self._load()

    def _load(self) -> None:
        try:
            raw = json.loads(self.path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return
        except (OSError, ValueError) as exc:
            self.problem = f"{self.path} could not be read ({exc}); using defaults"
            log.warning("settings file unreadable", extra={"path": str(self.path), "why": str(exc)})
            return
        stored = raw.get("settings") if isinstance(raw, dict) else None
        if not isinstance(stored, dict):
            self.problem = f"{self.path} has no settings object; using defaults"
            return
        # Keep every stored value that still validates; a bad one falls back to its default.
        for key, value in stored.items():
            try:
                self.settings.update(validate({key: value}))
            except BadInput as exc:
                log.warning("stored setting ignored", extra={"key": key, "why": exc.message})
        rev = raw.get("revision", 0)
        self.revision = rev if isinstance(rev, int) and rev >= 0 else 0
        self.persisted = True

    def _save(self) -> None:
        body = json.dumps(
            {
                "version": FILE_VERSION,
                "revision": self.revision,
                "saved": time.time(),
                "settings": self.settings,
            },
            indent=2,
        )
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".settings-", suffix=".tmp", dir=self.path.parent)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(body)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.path)  # atomic: readers see the old or the new file, never half
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def update(self, partial: dict[str, Any]) -> None:
        clean = validate(partial)
        with self._lock:
            self.settings.update(clean)
            self.revision += 1
            try:
                self._save()
                self.persisted, self.problem = True, ""
            except OSError as exc:
                # Still useful in memory; say why it will not survive a restart.
                self.persisted = False
                self.problem = f"settings not saved to {self.path}: {exc.strerror or exc}"
                log.warning("settings not saved", extra={"path": str(self.path), "why": str(exc)})

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            out = {
                "settings": dict(self.settings),
                "revision": self.revision,
                "boot": self.boot,
                "persisted": self.persisted,
                "path": str(self.path),
            }
            if self.problem:
                out["warning"] = self.problem
            return out


# ---- contours: the last image each client sent ----------------------------------------------


@dataclass
class Contour:
    source: str
    name: str
    image: np.ndarray
    time: float

    def summary(self) -> dict[str, Any]:
        h, w, c = self.image.shape
        return {
            "source": self.source,
            "name": self.name,
            "width": w,
            "height": h,
            "channels": c,
            "time": self.time,
            "age_s": round(time.time() - self.time, 3),
        }


class ContourStore:
    def __init__(self, max_sources: int = MAX_SOURCES) -> None:
        self.max_sources = max_sources
        self._lock = threading.Lock()
        self._by_source: dict[str, Contour] = {}

    def put(self, contour: Contour) -> None:
        with self._lock:
            self._by_source.pop(contour.source, None)
            self._by_source[contour.source] = contour  # dict order = oldest first
            while len(self._by_source) > self.max_sources:
                self._by_source.pop(next(iter(self._by_source)))

    def latest(self, source: str | None = None) -> Contour | None:
        with self._lock:
            if source is not None:
                return self._by_source.get(source)
            return next(reversed(self._by_source.values()), None)

    def summaries(self) -> list[dict[str, Any]]:
        with self._lock:
            return [c.summary() for c in reversed(self._by_source.values())]


_STATE_LOCK = threading.Lock()
_IN_PROCESS: dict[str, Any] = {}


def _state(job: Job) -> dict[str, Any]:
    # One store per daemon (Server.state); in-process callers share a module-level one.
    return job.context.state if job.context is not None else _IN_PROCESS


def settings_store(job: Job) -> SettingsStore:
    state = _state(job)
    with _STATE_LOCK:
        if "dhi.settings" not in state:
            state["dhi.settings"] = SettingsStore()
        return state["dhi.settings"]


def contour_store(job: Job) -> ContourStore:
    state = _state(job)
    with _STATE_LOCK:
        if "dhi.contours" not in state:
            state["dhi.contours"] = ContourStore()
        return state["dhi.contours"]


def _settings_reply(job: Job) -> Result:
    out = settings_store(job).snapshot()
    out["contours"] = contour_store(job).summaries()
    return Result(out)


@register("settings_get", "the shared hatching settings (light, texture, variant, seed)", True)
def settings_get(job: Job) -> Result:
    return _settings_reply(job)


@register(
    "settings_set",
    "change shared settings: {azimuth, elevation 0-90, texture, variant dm|sp|se, seed}",
    True,
)
def settings_set(job: Job) -> Result:
    if not job.args:
        raise BadInput(f"settings_set needs at least one of {sorted(CHECKS)}")
    settings_store(job).update(job.args)
    return _settings_reply(job)


def _source(args: dict[str, Any], default: str | None) -> str | None:
    if args.get("source") is None and default is None:
        return None
    source = arg_str(args, "source", default, max_len=64)
    if not _SOURCE_RE.match(source):
        raise BadInput(
            f'argument "source" must be 1-64 letters, digits or ._:@- (e.g. "gimp"), got {source!r}'
        )
    return source


@register("contour_put", 'keep the caller\'s contour image: {source, name} + buffer "image"')
def contour_put(job: Job) -> Result:
    source = _source(job.args, "default")
    assert source is not None
    name = arg_str(job.args, "name", "", max_len=256)
    image = np.array(image_buffer(job, "image"), copy=True)  # the request's frames are freed
    contour = Contour(source, name, image, time.time())
    contour_store(job).put(contour)
    return Result({"stored": contour.summary()})


@register("contour_get", "the most recent contour image, from any client or one {source}")
def contour_get(job: Job) -> Result:
    source = _source(job.args, None)
    meta_only = arg_bool(job.args, "meta_only", False)
    contour = contour_store(job).latest(source)
    if contour is None:
        whose = f'from source "{source}"' if source else "from any client"
        raise BadInput(
            f"the daemon holds no contour image {whose} yet: send one from GIMP "
            "(Filters › DHI › Hatch…) or open a PNG in the applet"
        )
    buffers = [] if meta_only else [("image", contour.image)]
    return Result(contour.summary(), buffers)
