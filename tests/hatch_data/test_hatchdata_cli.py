"""`dhi synth` / `dhi synth-preview` answer bad input with a clear message (no traceback)."""

from __future__ import annotations

import os
import shutil
import stat
from pathlib import Path

import pytest

from daemon.cli import main

HAS_BLENDER = shutil.which("blender") is not None


def _run(capsys: pytest.CaptureFixture, *argv: str) -> tuple[int, str]:
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse rejects a bad value with exit code 2
        code = int(exc.code or 0)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


@pytest.mark.parametrize("k", ["0", "7", "1-9", "x"])
def test_hatchdata_subset_out_of_range(
    capsys: pytest.CaptureFixture, tmp_path: Path, k: str
) -> None:
    code, err = _run(capsys, "synth", "--subset", k, "--out", str(tmp_path))
    assert code == 2 and "1..6" in err


def test_hatchdata_invalid_pmf(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    code, err = _run(
        capsys, "synth", "--subset", "2", "--out", str(tmp_path), "--pmf", "2/7,2/7,2/35,1/35,1/35"
    )
    assert code == 2 and "needs 6 values" in err
    code, err = _run(
        capsys, "synth", "--subset", "2", "--out", str(tmp_path), "--orientation-pmf", "1,1,1,1,1,1"
    )
    assert code == 2 and "sums to 6" in err


@pytest.mark.parametrize(
    ("light", "says"),
    [("135", "AZIMUTH,ELEVATION"), ("135,95", "elevation"), ("nan,40", "azimuth"), ("a,b", "")],
)
def test_hatchdata_bad_fixed_light(
    capsys: pytest.CaptureFixture, tmp_path: Path, light: str, says: str
) -> None:
    code, err = _run(capsys, "synth", "--subset", "1", "--out", str(tmp_path), "--light", light)
    assert code == 2 and "--light" in err and says in err


def test_hatchdata_progressive_study_commands() -> None:
    """Fig. 4.8's five sets: one held-out folder each, the study's own seed, the cube-only
    and fixed-light restrictions where the thesis has them."""
    from training.hatch_data.progressive import STUDY_SEED, synth_commands

    cmds = synth_commands("S", scenes=12, poses=2, size=96, workers=1)
    assert [c[c.index("--out") + 1] for c in cmds] == [
        "S/pose",
        "S/pose_lit",
        "S/pose_lit_shap",
        "S/txr",
        "S/all",
    ]
    for c in cmds:
        assert c[c.index("--seed") + 1] == str(STUDY_SEED) != "0"
        assert c[c.index("--test-fraction") + 1] == "1"
    pose, pose_lit, shap, txr, every = cmds
    assert "--light" in pose and "--light" not in pose_lit
    assert "cube=1" in pose[pose.index("--pmf") + 1] and "--pmf" not in shap
    assert "--texture" in shap and "--texture" not in txr
    assert every[every.index("--subset") + 1] == "1-6" and every[every.index("--scenes") + 1] == "2"


def test_hatchdata_wrong_texture_folder(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    (tmp_path / "tex").mkdir()
    (tmp_path / "tex" / "tone1.png").write_bytes(b"no")
    code, err = _run(
        capsys,
        "synth",
        "--subset",
        "1",
        "--out",
        str(tmp_path / "o"),
        "--texture",
        str(tmp_path / "tex"),
    )
    assert code == 2 and "tone1..tone4" in err


def test_hatchdata_blender_missing(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    code, err = _run(
        capsys,
        "synth",
        "--subset",
        "1",
        "--out",
        str(tmp_path),
        "--blender",
        str(tmp_path / "nope"),
    )
    assert code == 3 and "Blender not found" in err and "apt-get install" in err


def _fake_blender(tmp_path: Path, version: str) -> Path:
    # A stand-in for an old Blender binary: it only answers --version, as Blender does.
    path = tmp_path / f"blender-{version}"
    path.write_text(f"#!/bin/sh\necho 'Blender {version}'\n")
    path.chmod(path.stat().st_mode | stat.S_IXUSR)
    return path


def test_hatchdata_blender_too_old_or_new(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    code, err = _run(
        capsys,
        "synth",
        "--subset",
        "1",
        "--out",
        str(tmp_path / "o"),
        "--blender",
        str(_fake_blender(tmp_path, "2.79")),
    )
    assert code == 3 and "too old" in err
    code, err = _run(
        capsys,
        "synth",
        "--subset",
        "1",
        "--out",
        str(tmp_path / "o"),
        "--blender",
        str(_fake_blender(tmp_path, "4.5.1")),
    )
    assert code == 3 and "too new" in err


@pytest.mark.skipif(not HAS_BLENDER, reason="needs Debian's blender")
def test_hatchdata_unwritable_output(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    code, err = _run(capsys, "synth", "--subset", "1", "--out", str(blocker / "data"))
    assert code == 4 and "not writable" in err
    if os.geteuid() != 0:  # root ignores permission bits
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        code, err = _run(capsys, "synth", "--subset", "1", "--out", str(ro))
        assert code == 4 and "not writable" in err


def test_hatchdata_preview_bad_dir(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    code, err = _run(capsys, "synth-preview", str(tmp_path / "none"))
    assert code == 2 and "not a folder" in err
    code, err = _run(capsys, "synth-preview", str(tmp_path))
    assert code == 2 and "dhi synth" in err


def test_hatchdata_rerun_with_other_settings_is_refused(tmp_path: Path) -> None:
    """A rerun resumes by sample id, so changing what a sample looks like would silently mix
    two datasets in one folder: the first run records its settings, a changed rerun is
    refused with the difference, and growing the run (scenes, poses, shards) is allowed."""
    import json

    from training.hatch_data.synth import RUN_CONFIG, SynthConfig, SynthError, check_run_config

    def cfg(**kw: object) -> SynthConfig:
        base = {"out": tmp_path, "subsets": [1, 2], "scenes": 4, "poses": 2, "textures": ["a"]}
        return SynthConfig(**{**base, **kw})  # type: ignore[arg-type]

    check_run_config(cfg(light=(45.0, 40.0)))
    check_run_config(cfg(light=(135.0, 40.0)))  # no sample finished yet: settings may change
    recorded = json.loads((tmp_path / RUN_CONFIG).read_text())
    assert recorded["light"] == [135.0, 40.0] and recorded["line_px"] == 1.5
    sample = tmp_path / "s1" / "00000" / "p000"
    sample.mkdir(parents=True)
    (sample / "meta.json").write_text("{}")
    check_run_config(cfg(light=(135.0, 40.0), scenes=40, poses=8, subsets=[1, 2, 3], workers=2))
    with pytest.raises(SynthError, match=r"light: \[135.0, 40.0\] there, None now"):
        check_run_config(cfg())
    with pytest.raises(SynthError, match="seed: 0 there, 3 now.*new --out"):
        check_run_config(cfg(light=(135.0, 40.0), seed=3))
    (tmp_path / RUN_CONFIG).write_text("{torn")
    with pytest.raises(SynthError, match="unreadable"):
        check_run_config(cfg(light=(135.0, 40.0)))


def test_hatchdata_manifest_merge_on_a_full_disk(tmp_path: Path, monkeypatch) -> None:
    """A full disk while rewriting manifest.jsonl: a clear DiskFull (what to do, and that
    manifest.d/ still lists every sample), the old manifest kept whole, no temp file left."""
    import errno
    import json

    from training.hatch_data import manifest
    from training.hatch_data.blender import Blender
    from training.hatch_data.synth import DiskFull, SynthConfig, Writer

    cfg = SynthConfig(out=tmp_path, subsets=[1], scenes=1, poses=1)
    writer = Writer(cfg, Blender("blender", (3, 4, 1)))
    (tmp_path / manifest.MANIFEST).write_text('{"id": "old"}\n')
    real_open = Path.open

    def full(self: Path, mode: str = "r", *a, **kw):  # noqa: ANN001, ANN202 - Path.open's shape
        if "w" in mode and self.name.endswith(".tmp"):
            f = real_open(self, mode, *a, **kw)
            f.close()  # the file is created, then the disk runs out while it is written
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_open(self, mode, *a, **kw)

    monkeypatch.setattr(Path, "open", full)
    with pytest.raises(DiskFull, match=r"full.*manifest\.d/.*rerun"):
        writer.merge(finished=False)
    monkeypatch.undo()
    assert json.loads((tmp_path / manifest.MANIFEST).read_text()) == {"id": "old"}
    assert not list(tmp_path.glob(".*.tmp"))
