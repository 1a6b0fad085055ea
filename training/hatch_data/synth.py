"""`dhi synth`: SHAD3S synthesis across shards and Blender workers, resumable and atomic.

Scenes are numbered per subset; the (subset, scene) pairs of a run are dealt to shards by
`global index % n == i`, so any scheduler can run shard i of n anywhere (a cluster array job,
Ray, a shell loop) into a shared folder. Inside a shard, W Blender processes render disjoint
scene lists and stream one event per finished pose; the host post-processes it, writes the
sample into a temporary folder and renames it into place (a sample folder exists only when
complete), then appends its manifest line. A rerun skips every finished sample.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import os
import queue
import shutil
import subprocess
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from blender_scripts.grammar import GrammarConfig, scene_rng
from daemon.hatch.infer import TAM_REFERENCE_SIZE, scale_texture
from daemon.hatch.tam import load_texture_set
from daemon.imageio import save_png
from training.hatch_data import manifest
from training.hatch_data.blender import Blender
from training.hatch_data.exr import ExrError, read_exr
from training.hatch_data.postprocess import POSTPROCESS_VERSION, Breakpoints, Passes, sample_images

log = logging.getLogger("dhi.synth")


class SynthError(RuntimeError):
    """A run that cannot go on; the message says why and what to do."""


class DiskFull(SynthError):
    pass


@dataclass
class SynthConfig:
    out: Path
    subsets: list[int]
    scenes: int
    poses: int
    size: int = 256
    samples: int = 4
    seed: int = 0
    shard: int = 0
    shards: int = 1
    workers: int = 1
    textures: list[str] = field(default_factory=list)  # catalogue names or folders
    background: str = "white"  # or "hatched" (the DM:WB variant)
    shadows: bool = True  # False: the SP:WS variant, no ground shadow in the sketch
    grammar: dict[str, Any] = field(default_factory=dict)  # GrammarConfig fields but max_solids
    test_fraction: float = 0.1
    max_attempts: int = 25
    line_px: float | None = None  # Freestyle thickness; default 1.5 px at 256²
    work_dir: Path | None = None  # scratch for Blender's passes (default: the system temp dir)
    first_scene: int = 0
    light: tuple[float, float] | None = None  # (azimuth, elevation): fixed; None: random per pose


# What decides a sample's pixels. A rerun into the same folder must keep these (it resumes);
# how many scenes, poses and subsets, the sharding, workers and scratch may change.
RUN_CONFIG = "synth_config.json"
CONTENT_SETTINGS = (
    "size",
    "samples",
    "seed",
    "textures",
    "background",
    "shadows",
    "grammar",
    "test_fraction",
    "max_attempts",
    "line_px",
    "light",
)


def resolved_line_px(cfg: SynthConfig) -> float:
    return cfg.line_px if cfg.line_px is not None else max(1.0, 1.5 * cfg.size / 256)


def content_settings(cfg: SynthConfig) -> dict[str, Any]:
    """The settings a dataset folder records, as JSON values (tuples become lists)."""
    values = {k: getattr(cfg, k) for k in CONTENT_SETTINGS}
    values["line_px"] = resolved_line_px(cfg)
    # A folder by its absolute path, so a rerun from another working directory still matches.
    values["textures"] = [
        str(Path(t).resolve()) if Path(t).is_dir() else str(t) for t in cfg.textures
    ]
    values["postprocess_version"] = POSTPROCESS_VERSION
    return json.loads(json.dumps(values))


def check_run_config(cfg: SynthConfig) -> None:
    """Record the folder's settings on its first run; refuse a rerun that would change them,
    since resuming skips finished samples and would silently mix two kinds of data."""
    path = cfg.out / RUN_CONFIG
    want = content_settings(cfg)
    # A folder with no finished sample yet (a run stopped before its first) takes new settings.
    if not path.exists() or next(cfg.out.glob("s[0-9]/*/p*/meta.json"), None) is None:
        tmp = cfg.out / f".{RUN_CONFIG}.{os.getpid()}.tmp"
        tmp.write_text(json.dumps(want, indent=1, sort_keys=True) + "\n", encoding="utf-8")
        os.replace(tmp, path)
        return
    try:
        have = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(have, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as exc:
        raise SynthError(
            f"{path} is unreadable ({exc}); it records the settings of the samples in "
            f"{cfg.out}. Restore it, or render into a new --out"
        ) from None
    changed = [k for k in sorted(set(want) | set(have)) if want.get(k) != have.get(k)]
    if changed:
        diff = "; ".join(f"{k}: {have.get(k)!r} there, {want.get(k)!r} now" for k in changed)
        raise SynthError(
            f"{cfg.out} holds samples rendered with other settings ({diff}). A rerun resumes "
            f"and would mix them: give the folder's settings again (see {path}), or render "
            "into a new --out"
        )


def pose_config(light: tuple[float, float] | None) -> dict[str, Any]:
    """The Blender job's PoseConfig fields: a fixed light is a range of one value."""
    if light is None:
        return {}
    az, el = light
    return {"light_azimuth_deg": [az, az], "light_elevation_deg": [el, el]}


def scene_seed(seed: int, subset: int, scene: int) -> int:
    digest = hashlib.sha256(f"shad3s:{seed}:{subset}:{scene}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def scene_split(seed: int, subset: int, scene: int, test_fraction: float) -> str:
    """Train/test by scene (never by pose), seeded: all poses of a scene share a split."""
    digest = hashlib.sha256(f"split:{seed}:{subset}:{scene}".encode()).digest()
    return "test" if int.from_bytes(digest[:8], "little") / 2**64 < test_fraction else "train"


def sample_id(subset: int, scene: int, pose: int) -> str:
    return f"s{subset}-{scene:05d}-p{pose:03d}"


def sample_dir(subset: int, scene: int, pose: int) -> str:
    return f"s{subset}/{scene:05d}/p{pose:03d}"


def check_writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"ok")
        probe.unlink()
    except OSError as exc:
        raise SynthError(
            f"the output folder {out} is not writable ({exc.strerror or exc}); "
            "choose another --out or fix its permissions"
        ) from None


def global_index(cfg: SynthConfig, subset: int, scene: int) -> int:
    """The position of (subset, scene) in the run; shard i of n owns positions = i mod n."""
    return (scene - cfg.first_scene) * len(cfg.subsets) + cfg.subsets.index(subset)


@dataclass
class Plan:
    scenes: list[dict[str, Any]]  # Blender job entries for this shard, with only pending poses
    total: int  # samples this shard owns
    done: int  # of which already on disk


def plan(cfg: SynthConfig, work: Path | None = None) -> Plan:
    scenes, total, done = [], 0, 0
    work = work or cfg.out / ".work"
    # Scene-major order: a run cut short still covers every subset evenly.
    for s in range(cfg.first_scene, cfg.first_scene + cfg.scenes):
        for k in cfg.subsets:
            if global_index(cfg, k, s) % cfg.shards != cfg.shard:
                continue
            pending = []
            for p in range(cfg.poses):
                total += 1
                if (cfg.out / sample_dir(k, s, p) / "meta.json").exists():
                    done += 1
                else:
                    pending.append([p, str(work / sample_id(k, s, p))])
            if pending:
                scenes.append(
                    {
                        "key": f"s{k}-{s:05d}",
                        "subset": k,
                        "scene": s,
                        "seed": scene_seed(cfg.seed, k, s),
                        "grammar": {**cfg.grammar, "max_solids": k},
                        "poses": pending,
                    }
                )
    return Plan(scenes, total, done)


class Writer:
    """Post-processes pose events into sample folders and keeps the manifest."""

    def __init__(self, cfg: SynthConfig, blender: Blender) -> None:
        self.cfg = cfg
        self.blender = blender
        self.texture_names = cfg.textures
        # Textures are drawn for 256² images: scale them with the image so strokes keep their
        # size relative to the object (recorded in meta.json as texture.scale).
        self.texture_scale = cfg.size / TAM_REFERENCE_SIZE
        self.textures = {
            name: scale_texture(load_texture_set(name), self.texture_scale) for name in cfg.textures
        }
        self.shard_manifest = manifest.shard_manifest(cfg.out, cfg.shard, cfg.shards)
        self.shard_manifest.parent.mkdir(parents=True, exist_ok=True)
        self.rejects = cfg.out / "rejects.jsonl"
        self.timings: list[dict[str, float]] = []
        self.written = 0
        self._last_merge = 0.0

    def repair(self) -> int:
        """Add manifest lines for samples renamed into place just before a kill."""
        listed = {r["id"] for r in manifest.read_jsonl(self.shard_manifest)}
        added = 0
        for meta in self.cfg.out.glob("s[1-6]/*/p*/meta.json"):
            folder = meta.parent  # s<K>/<scene>/p<pose>: the id follows from the path
            try:
                sub, scene, pose = (
                    int(folder.parts[-3][1:]),
                    int(folder.parts[-2]),
                    int(folder.name[1:]),
                )
            except ValueError:
                continue
            if sample_id(sub, scene, pose) in listed:
                continue
            rec = manifest.record_for(self.cfg.out, folder)
            in_run = sub in self.cfg.subsets and 0 <= scene - self.cfg.first_scene < self.cfg.scenes
            if in_run and global_index(self.cfg, sub, scene) % self.cfg.shards == self.cfg.shard:
                self._append(rec)
                added += 1
        return added

    def _append(self, rec: dict[str, Any]) -> None:
        with self.shard_manifest.open("a", encoding="utf-8") as f:
            f.write(json.dumps(rec, sort_keys=True) + "\n")
            f.flush()

    def reject(self, event: dict[str, Any]) -> None:
        log.info(
            "rejected composite %s attempt %s (%s): %s",
            event["scene"],
            event["attempt"],
            event["prefix"],
            event["reason"],
        )
        with self.rejects.open("a", encoding="utf-8") as f:
            f.write(json.dumps(event) + "\n")

    def pose(self, spec: dict[str, Any], event: dict[str, Any]) -> None:
        t_start = time.perf_counter()
        cfg = self.cfg
        pose = event["pose"]
        k, s, p = spec["subset"], spec["scene"], pose["index"]
        sid = sample_id(k, s, p)
        rng = scene_rng(spec["seed"], "texture", p)
        texture = rng.choice(self.texture_names)
        tex = self.textures[texture]
        offset = (rng.randrange(tex.shape[1]), rng.randrange(tex.shape[2]))
        files = event["files"]
        try:
            passes = Passes(
                diffuse=read_exr(files["DiffDir"])["R"],
                index=read_exr(files["IndexOB"])["R"],
                lines=read_exr(files["Freestyle"])["A"],
            )
        except (OSError, ExrError, KeyError) as exc:
            raise SynthError(
                f"Blender did not leave readable passes for {sid} in {event['dir']} ({exc}); "
                "is the scratch disk full? (--work-dir chooses another)"
            ) from None
        images = sample_images(
            passes,
            pose["light_azimuth"],
            pose["light_elevation"],
            pose["light_world"][2],
            tex,
            offset,
            cfg.background,
            cfg.shadows,
        )
        meta = {
            "id": sid,
            "subset": k,
            "scene": s,
            "pose": p,
            "seed": spec["seed"],
            "run_seed": cfg.seed,
            "split": scene_split(cfg.seed, k, s, cfg.test_fraction),
            "size": cfg.size,
            "csg": event["composite"],
            "attempt": event["attempt"],
            "rejects": event["rejects"],
            "solid": event["stats"],
            "camera": {
                key: pose[key]
                for key in (
                    "camera_azimuth_deg",
                    "camera_polar_deg",
                    "distance",
                    "target",
                    "location",
                    "right",
                    "lens_mm",
                    "sensor_mm",
                )
            },
            "light": {
                "azimuth": pose["light_azimuth"],
                "elevation": pose["light_elevation"],
                "world": pose["light_world"],
                "convention": "daemon.hatch.light: azimuth about world up, 0 = camera right on "
                "the ground, 90 = away from the camera; elevation above the ground; degrees",
            },
            "texture": {
                "name": texture if not Path(texture).is_dir() else Path(texture).name,
                "source": texture,
                "offset": list(offset),
                "scale": self.texture_scale,
            },
            "variant": {"background": cfg.background, "shadows": cfg.shadows},
            "breakpoints": asdict(Breakpoints()),
            "postprocess": POSTPROCESS_VERSION,
            "render": {
                "engine": "CYCLES",
                "samples": cfg.samples,
                "blender": ".".join(map(str, self.blender.version)),
            },
        }
        final = cfg.out / sample_dir(k, s, p)
        tmp = cfg.out / ".tmp" / f"{sid}.{os.getpid()}"
        try:
            if tmp.exists():
                shutil.rmtree(tmp)
            tmp.mkdir(parents=True)
            for name, img in images.items():
                save_png(tmp / f"{name}.png", img)
            (tmp / "meta.json").write_text(
                json.dumps(meta, indent=1, sort_keys=True), encoding="utf-8"
            )
            final.parent.mkdir(parents=True, exist_ok=True)
            if final.exists():  # another worker of a racing run finished it first
                shutil.rmtree(tmp)
            else:
                os.replace(tmp, final)
            self._append(manifest.record_for(cfg.out, final))
        except OSError as exc:
            shutil.rmtree(tmp, ignore_errors=True)
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                raise DiskFull(
                    f"the disk holding {cfg.out} is full after {self.written} new samples; the "
                    "half-written sample was removed. Free some space and rerun the same command: "
                    "finished samples are kept and skipped"
                ) from None
            raise SynthError(f"could not write sample {sid} under {cfg.out}: {exc}") from None
        finally:
            work = Path(event["dir"])
            shutil.rmtree(work, ignore_errors=True)
        self.written += 1
        self.timings.append(
            {
                "scene": event["scene"],
                "build_s": event["build_s"],
                "boolean_s": event["boolean_s"],
                "render_s": event["render_s"],
                "post_s": time.perf_counter() - t_start,
                "n_leaves": event["composite"]["n_leaves"],
            }
        )
        if time.monotonic() - self._last_merge > 20.0:
            self.merge(finished=False)

    def merge(self, finished: bool) -> int:
        self._last_merge = time.monotonic()
        try:
            count = manifest.merge(self.cfg.out)
            manifest.write_status(self.cfg.out, count, finished)
        except OSError as exc:
            if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise
            raise DiskFull(
                f"the disk holding {self.cfg.out} is full: manifest.jsonl could not be rewritten "
                "(manifest.d/ still lists every finished sample). Free some space and rerun the "
                "same command, or `dhi synth --merge --out DIR`"
            ) from None
        return count


def _reader(proc: subprocess.Popen, worker: int, events: queue.Queue) -> None:
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.startswith("SHAD3S "):
            try:
                events.put((worker, json.loads(line[7:])))
            except json.JSONDecodeError:
                continue
    events.put((worker, {"event": "exit", "code": proc.wait()}))


def run(cfg: SynthConfig, blender: Blender, progress: Any = None) -> dict[str, Any]:
    """Render every pending sample of this shard; returns counts and per-stage timings."""
    check_writable(cfg.out)
    GrammarConfig(max_solids=max(cfg.subsets), **cfg.grammar)  # validate before Blender starts
    check_run_config(cfg)
    writer = Writer(cfg, blender)
    repaired = writer.repair()
    # Blender's EXR passes go to local scratch, not the dataset disk (which may be shared or full).
    work = Path(tempfile.mkdtemp(prefix="dhi-synth-", dir=cfg.work_dir))
    pl = plan(cfg, work)
    if progress is not None:
        progress.reset(total=pl.total)
        progress.update(pl.done)
    if not pl.scenes:
        shutil.rmtree(work, ignore_errors=True)
        count = writer.merge(finished=True)
        return {
            "total": pl.total,
            "done_before": pl.done,
            "written": 0,
            "repaired": repaired,
            "count": count,
            "timings": [],
        }
    nworkers = max(1, min(cfg.workers, len(pl.scenes)))
    chunks = [pl.scenes[w::nworkers] for w in range(nworkers)]
    specs = {sc["key"]: sc for sc in pl.scenes}
    jobdir = work
    events: queue.Queue = queue.Queue()
    procs: list[subprocess.Popen] = []
    line_px = resolved_line_px(cfg)
    failed_scenes: list[str] = []
    try:
        for w, chunk in enumerate(chunks):
            job = {
                "size": cfg.size,
                "samples": cfg.samples,
                "line_px": line_px,
                "max_attempts": cfg.max_attempts,
                "pose": pose_config(cfg.light),
                "scenes": chunk,
                "threads": 1,
            }
            job_path = jobdir / f"worker{w}.json"
            job_path.write_text(json.dumps(job), encoding="utf-8")
            logf = (jobdir / f"worker{w}.log").open("w", encoding="utf-8")
            proc = subprocess.Popen(
                blender.command("render_shad3s.py", str(job_path)),
                stdout=subprocess.PIPE,
                stderr=logf,
                text=True,
                bufsize=1,
            )
            procs.append(proc)
            threading.Thread(target=_reader, args=(proc, w, events), daemon=True).start()
        running = len(procs)
        while running:
            w, ev = events.get()
            kind = ev.get("event")
            if kind == "pose":
                writer.pose(specs[ev["scene"]], ev)
                if progress is not None:
                    progress.update(1)
            elif kind == "reject":
                writer.reject(ev)
            elif kind == "scene_failed":
                failed_scenes.append(ev["scene"])
                log.warning("scene %s: every attempt was degenerate", ev["scene"])
                if progress is not None:
                    progress.update(len(specs[ev["scene"]]["poses"]))
            elif kind == "error":
                raise SynthError(
                    f"Blender worker {w} failed: {ev['message']} (log: {jobdir}/worker{w}.log)"
                )
            elif kind == "exit":
                running -= 1
                if ev["code"] not in (0, None):
                    raise SynthError(
                        f"Blender worker {w} exited with code {ev['code']}; see {jobdir}/worker{w}.log"
                    )
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        # Best effort: manifest.d/ already lists every finished sample, and a merge that fails
        # on a full disk must not hide why the run stopped (the last merge below says so).
        with contextlib.suppress(DiskFull):
            writer.merge(finished=False)
    # Scenes whose every composite was degenerate stay pending; they do not block "finished".
    finished = all(sc["key"] in failed_scenes for sc in plan(cfg, work).scenes)
    shutil.rmtree(work, ignore_errors=True)  # kept above on errors: the worker logs are there
    with contextlib.suppress(OSError):
        (cfg.out / ".tmp").rmdir()  # only if empty: a racing run may still be writing
    count = writer.merge(finished=finished)
    return {
        "total": pl.total,
        "done_before": pl.done,
        "written": writer.written,
        "repaired": repaired,
        "count": count,
        "failed_scenes": failed_scenes,
        "timings": writer.timings,
    }


def stage_summary(timings: list[dict[str, Any]]) -> dict[str, float]:
    """Mean seconds per sample for each stage; a scene's build and booleans are shared by
    its poses, so they are spread over them."""
    if not timings:
        return {}
    scenes = {t["scene"]: t for t in timings}
    n = len(timings)
    return {
        "build_s": sum(t["build_s"] for t in scenes.values()) / n,
        "boolean_s": sum(t["boolean_s"] for t in scenes.values()) / n,
        "render_s": float(np.mean([t["render_s"] for t in timings])),
        "post_s": float(np.mean([t["post_s"] for t in timings])),
    }
