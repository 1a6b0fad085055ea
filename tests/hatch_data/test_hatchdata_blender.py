"""Real Blender runs (slow tier): SHAD3S samples, resume, variants, the gnomon twin, full disk."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from blender_scripts.grammar import Composite, decode, encode
from daemon.cli import main
from daemon.hatch.gnomon import render_gnomon, spec, tone
from daemon.hatch.light import light_vector_camera
from training.hatch_data import manifest
from training.hatch_data.blender import find_blender
from training.hatch_data.exr import read_exr
from training.hatch_data.postprocess import OUTPUTS

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        shutil.which("blender") is None, reason="needs Debian's blender (apt-get install blender)"
    ),
]
SIZE = 128


def _synth(out: Path, *extra: str) -> int:
    return main(
        [
            "synth",
            "--subset",
            "2,5",
            "--scenes",
            "1",
            "--poses",
            "2",
            "--size",
            str(SIZE),
            "--seed",
            "7",
            "--out",
            str(out),
            "--quiet",
            *extra,
        ]
    )


def _grey(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("shad3s") / "A"
    assert _synth(out) == 0
    return out


def _samples(root: Path) -> list[dict]:
    return manifest.read_jsonl(root / "manifest.jsonl")


def test_hatchdata_all_files_and_sizes(dataset: Path) -> None:
    recs = _samples(dataset)
    assert len(recs) == 4 and {r["subset"] for r in recs} == {2, 5}
    assert manifest.verify(dataset) == []
    for rec in recs:
        folder = dataset / rec["path"]
        for name in OUTPUTS:
            img = Image.open(folder / f"{name}.png")
            assert img.mode == "L" and img.size == (SIZE, SIZE), (rec["id"], name)
        assert rec["split"] in ("train", "test") and 0 <= rec["light"]["elevation"] <= 90
    assert "finished: yes" in (dataset / "STATUS.txt").read_text()


def _object(folder: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    m = {n: _grey(folder / f"{n}.png") == 0 for n in ("hi", "mid", "sha", "shw")}
    return m["hi"] | m["mid"] | m["sha"], m


def test_hatchdata_masks_partition_the_object(dataset: Path) -> None:
    for rec in _samples(dataset):
        obj, m = _object(dataset / rec["path"])
        count = m["hi"].astype(int) + m["mid"] + m["sha"]
        assert count.max() == 1, "a pixel is in two masks"
        assert obj.sum() > 200
        assert not (m["shw"] & obj).any()


def test_hatchdata_contour_lies_on_the_silhouette(dataset: Path) -> None:
    k = np.ones((5, 5), np.uint8)
    for rec in _samples(dataset):
        folder = dataset / rec["path"]
        obj, _ = _object(folder)
        o8 = obj.astype(np.uint8)
        boundary = obj & ~cv2.erode(o8, np.ones((3, 3), np.uint8)).astype(bool)
        ink = _grey(folder / "cnt.png") < 128
        near_ink = cv2.dilate(ink.astype(np.uint8), k).astype(bool)
        assert near_ink[boundary].mean() > 0.9, rec["id"]
        assert cv2.dilate(o8, k).astype(bool)[ink].mean() > 0.95, rec["id"]


def _ground_points(cam: dict, rows: np.ndarray, cols: np.ndarray, size: int) -> np.ndarray:
    """Back-project pixels through the pinhole camera of meta.json onto the ground z = 0."""
    c = np.asarray(cam["location"])
    f = np.asarray(cam["target"]) - c
    f /= np.linalg.norm(f)
    r = np.asarray(cam["right"])
    u = np.cross(r, f)
    k = cam["sensor_mm"] / cam["lens_mm"] / size
    x = (cols + 0.5 - size / 2) * k
    y = -(rows + 0.5 - size / 2) * k
    d = f[None] + x[:, None] * r[None] + y[:, None] * u[None]
    t = -c[2] / d[:, 2]
    return c[None] + t[:, None] * d


def test_hatchdata_shadow_falls_away_from_the_light(dataset: Path) -> None:
    # The solid is centred on the world origin: its ground shadow must lie on the far side.
    checked = 0
    for rec in _samples(dataset):
        folder = dataset / rec["path"]
        meta = json.loads((folder / "meta.json").read_text())
        _, m = _object(folder)
        if m["shw"].sum() < 30:
            continue
        rows, cols = np.nonzero(m["shw"])
        pts = _ground_points(meta["camera"], rows, cols, SIZE)
        light = np.asarray(meta["light"]["world"])
        along = pts[:, :2] @ light[:2]
        # Wide solids shadow some ground on the light's side of the origin, but the bulk of
        # the shadow, and its centroid, lie away from the light.
        assert along.mean() < 0 and (along < 0).mean() > 0.6, (
            rec["id"],
            along.mean(),
            (along < 0).mean(),
        )
        checked += 1
    assert checked >= 1


def test_hatchdata_meta_json_round_trips(dataset: Path) -> None:
    for rec in _samples(dataset):
        meta = json.loads((dataset / rec["path"] / "meta.json").read_text())
        comp = Composite.from_json(meta["csg"])
        assert encode(decode(meta["csg"]["prefix"])) == meta["csg"]["prefix"]
        assert Composite.from_json(comp.to_json()).to_json() == meta["csg"]
        assert json.loads(json.dumps(meta)) == meta
        assert (
            meta["light"]["azimuth"] == rec["light"]["azimuth"]
            and meta["texture"]["name"] == rec["texture"]
        )
        assert math.isclose(np.linalg.norm(meta["light"]["world"]), 1.0, abs_tol=1e-9)
        assert np.array_equal(
            _grey(dataset / rec["path"] / "ill.png"),
            render_gnomon(meta["light"]["azimuth"], meta["light"]["elevation"], SIZE),
        )


def test_hatchdata_same_seed_same_images_and_resume(dataset: Path, tmp_path: Path) -> None:
    other = tmp_path / "B"
    assert _synth(other) == 0
    for rec in _samples(dataset):
        for name in OUTPUTS:
            a, b = (
                _grey(dataset / rec["path"] / f"{name}.png"),
                _grey(other / rec["path"] / f"{name}.png"),
            )
            assert np.array_equal(a, b), (rec["id"], name)
    # Resume: a removed sample is rendered again, identically; the rest are skipped.
    rec = _samples(other)[1]
    shutil.rmtree(other / rec["path"])
    assert _synth(other) == 0
    assert len(_samples(other)) == 4
    assert np.array_equal(
        _grey(other / rec["path"] / "sk.png"), _grey(dataset / rec["path"] / "sk.png")
    )


def test_hatchdata_variants_and_user_textures(tmp_path: Path) -> None:
    tex = tmp_path / "scans"
    tex.mkdir()
    for i in range(4):
        arr = np.full((96, 96), 255, np.uint8)
        arr[:, :: 8 - i] = 0
        Image.fromarray(arr).save(tex / f"tone{i + 1}.png")
    out = tmp_path / "V"
    code = main(
        [
            "synth",
            "--subset",
            "3",
            "--scenes",
            "1",
            "--poses",
            "1",
            "--size",
            "96",
            "--out",
            str(out),
            "--texture",
            str(tex),
            "--background",
            "hatched",
            "--shadows",
            "off",
            "--quiet",
        ]
    )
    assert code == 0
    (rec,) = _samples(out)
    meta = json.loads((out / rec["path"] / "meta.json").read_text())
    assert meta["variant"] == {"background": "hatched", "shadows": False}
    assert rec["texture"] == "scans" and meta["texture"]["source"] == str(tex)
    assert (_grey(out / rec["path"] / "shw.png") == 255).all()
    obj, _ = _object(out / rec["path"])
    sk = _grey(out / rec["path"] / "sk.png")
    assert sk[~obj].min() < 128  # the background is hatched


def test_hatchdata_fixed_light_for_every_pose(tmp_path: Path) -> None:
    """`--light AZ,EL` (Fig. 4.8's POSE set): every pose gets that camera-relative light."""
    out = tmp_path / "L"
    argv = ["synth", "--subset", "1", "--scenes", "1", "--poses", "2", "--size", "64"]
    assert main([*argv, "--light", "135,40", "--out", str(out), "--quiet"]) == 0
    recs = _samples(out)
    assert len(recs) == 2
    for rec in recs:
        light = json.loads((out / rec["path"] / "meta.json").read_text())["light"]
        assert light["azimuth"] == pytest.approx(135.0) and light["elevation"] == pytest.approx(
            40.0
        )
    # A rerun into the folder with another light would resume and mix two lights: refused,
    # and nothing is rendered or lost; more poses with the same light extend it.
    assert main([*argv, "--light", "45,40", "--out", str(out), "--quiet"]) == 4
    assert len(_samples(out)) == 2
    more = [a if a != "2" else "3" for a in argv]
    assert main([*more, "--light", "135,40", "--out", str(out), "--quiet"]) == 0
    assert len(_samples(out)) == 3


def test_hatchdata_gnomon_blender_matches_numpy(tmp_path: Path) -> None:
    lights = [(az, el) for az in range(0, 360, 60) for el in (25, 55)]  # 12 lights
    job = {
        "spec": spec(),
        "size": 128,
        "samples": 16,
        "out_dir": str(tmp_path),
        "lights": [light_vector_camera(a, e) for a, e in lights],
    }
    (tmp_path / "job.json").write_text(json.dumps(job))
    blender = find_blender()
    proc = subprocess.run(
        blender.command("render_gnomon.py", str(tmp_path / "job.json")),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert '"event": "done"' in proc.stdout, proc.stdout[-2000:]
    for k, (az, el) in enumerate(lights):
        d = read_exr(tmp_path / f"light{k:03d}" / "DiffDir0001.exr")["R"]
        c = read_exr(tmp_path / f"light{k:03d}" / "DiffCol0001.exr")["R"]
        ref = tone(d * c).astype(np.float64)
        mse = np.mean((ref - render_gnomon(az, el, 128)) ** 2)
        psnr = 10 * math.log10(255**2 / max(mse, 1e-12))
        assert psnr >= 30.0, (az, el, psnr)


def test_hatchdata_full_disk_then_resume(tmp_path: Path) -> None:
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=160k", "tmpfs", str(mnt)], capture_output=True
    ).returncode:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        out = mnt / "data"
        args = [
            "synth",
            "--subset",
            "1",
            "--scenes",
            "2",
            "--poses",
            "3",
            "--size",
            "96",
            "--out",
            str(out),
            "--quiet",
        ]
        code = main(args)
        assert code == 4
        done = _samples(out) if (out / "manifest.jsonl").exists() else []
        assert len(done) < 6
        for meta in out.glob("s1/*/p*/meta.json"):  # no half-written sample survived
            assert all((meta.parent / f"{n}.png").exists() for n in OUTPUTS)
        subprocess.run(["mount", "-o", "remount,size=20m", str(mnt)], check=True)
        assert main(args) == 0
        assert len(_samples(out)) == 6 and manifest.verify(out) == []
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _composite(prefix: str, prims: list[tuple[str, tuple, tuple]]) -> dict:
    return {
        "prefix": prefix,
        "n_leaves": len(prims),
        "n_single": len(prims),
        "n_pairs": 0,
        "primitives": [
            {
                "index": i,
                "kind": k,
                "orientation": "+Z",
                "scale": list(s),
                "translation": list(t),
                "symmetric_with": None,
                "mirror_axis": None,
                "mirror_centre": None,
            }
            for i, (k, s, t) in enumerate(prims)
        ],
    }


def test_hatchdata_degenerate_composites_rejected_with_reason(tmp_path: Path) -> None:
    cases = {
        # a small cube minus a big one that swallows it: nothing is left
        "empty": _composite(
            "− 0 1", [("cube", (0.3, 0.3, 0.3), (0, 0, 0.1)), ("cube", (1, 1, 1), (0, 0, 0.1))]
        ),
        # a big cube minus a slightly smaller, offset one: a thin shell, a sliver
        "tiny": _composite(
            "− 0 1",
            [("cube", (1, 1, 1), (0, 0, 0)), ("cube", (0.995, 0.995, 0.995), (0, 0, 0.003))],
        ),
    }
    scenes = [
        {
            "key": name,
            "seed": 1,
            "grammar": {"max_solids": 2},
            "composite": comp,
            "poses": [[0, str(tmp_path / name)]],
        }
        for name, comp in cases.items()
    ]
    job = {
        "size": 64,
        "samples": 1,
        "line_px": 1.0,
        "max_attempts": 1,
        "pose": {},
        "scenes": scenes,
    }
    (tmp_path / "job.json").write_text(json.dumps(job))
    proc = subprocess.run(
        find_blender().command("render_shad3s.py", str(tmp_path / "job.json")),
        capture_output=True,
        text=True,
        timeout=300,
    )
    events = [
        json.loads(line[7:]) for line in proc.stdout.splitlines() if line.startswith("SHAD3S ")
    ]
    rejects = {e["scene"]: e["reason"] for e in events if e["event"] == "reject"}
    assert set(rejects) == {"empty", "tiny"}, events
    assert rejects["empty"].startswith("empty") and rejects["tiny"].startswith("tiny")
    assert {e["scene"] for e in events if e["event"] == "scene_failed"} == {"empty", "tiny"}
