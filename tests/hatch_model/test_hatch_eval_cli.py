"""`dhi eval-hatch` end to end on the committed fixture with a tiny trained and shipped model:
Table 4.1 (with FID/KID or the reason it is missing), the light-consistency ceiling per shape,
the Fig. 4.9 grid and the probe sheet."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

from training.hatch import fid
from training.hatch.cli import cmd_eval
from training.hatch.light_consistency import SHAPES

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "shad3s"


@pytest.mark.slow  # trains 2 tiny iterations, exports, times, hatches the probe 192 times
def test_hatch_eval_shipped_variants_table_grid_and_ceiling(tmp_path: Path, monkeypatch) -> None:
    import argparse

    import daemon.weights
    import training.hatch.export
    from training.hatch.config import TrainConfig
    from training.hatch.train import Trainer

    cfg = TrainConfig.from_dict(
        {
            "data": str(FIXTURE),
            "size": 64,
            "batch": 2,
            "iterations": 2,
            "model": {"variant": "dm", "ngf": 8, "ndf": 8, "depth": 4, "head": "tam"},
            "log_every": 1,
            "sample_every": 0,
            "ckpt_every": 2,
            "threads": 1,
        }
    )
    run = tmp_path / "run"
    Trainer(cfg, run).train(show_progress=False)
    wdir = tmp_path / "weights"
    training.hatch.export.export(run / "ckpt_last.pt", "hatch_dm", weights_dir=wdir, command="t")
    # the shipped weights are the lead's: every weights path of this test points into tmp_path
    monkeypatch.setattr(daemon.weights, "WEIGHTS_DIR", wdir)
    monkeypatch.setattr(training.hatch.export, "WEIGHTS_DIR", wdir)
    out = tmp_path / "eval"
    ns = argparse.Namespace(
        model=["shipped"],
        label=None,
        data=str(FIXTURE),
        split="test",
        limit=4,
        out=str(out),
        threads=1,
        no_light=False,
        no_fid=False,
        update_card=False,
        curves=None,
        texture_study=False,
    )
    assert cmd_eval(ns) == 0
    table = (out / "table.md").read_text()
    assert "| DM |" in table and "| SP | – | not shipped" in table and "| SE | – |" in table
    assert "TAM ground truth (ceiling)" in table and "Inception score: not computed" in table
    metrics = json.loads((out / "metrics.json").read_text())["DM"]
    # the speed targets time the whole `hatch` pipeline on a canvas, not the network alone
    for side in (256, 1024):
        assert metrics[f"cpu_ms_{side}_end_to_end"] > 0
    assert "`hatch`, 256² / 1024² canvas, ms" in table
    acc = metrics["tone_accuracy"]  # the TAM head's tones against the rebuilt tone maps
    assert 0.0 <= acc["balanced"] <= 1.0 and "0" in acc and "Tone accuracy per true tone" in table
    lc = metrics["light_consistency"]
    assert set(lc["ground_truth_correlation"]) == {*SHAPES, "mean"}
    assert lc["ground_truth_correlation"]["mean"] > 0.6 and lc["texture_origins"] == 8
    assert all("ground_truth_correlation" in c for c in lc["per_case"].values())
    if fid.availability() is None:
        assert metrics["fid"] >= 0 and metrics["kid_std"] >= 0 and metrics["fid_samples"] == 4
    else:
        assert metrics["fid"] is None and "setup-eval.sh" in metrics["fid_status"]
        assert "not available" in table
    grid = cv2.imread(str(out / "grid.png"))
    assert grid is not None and grid.shape[1] == 3 * (64 + 4)  # IN | DM | GT at 64²
    assert cv2.imread(str(out / "light_dm.png")) is not None


def test_hatch_eval_progressive_study_table_and_grid(tmp_path: Path) -> None:
    """Fig. 4.8: every model on each study set present, in the study's order; a clear error
    when none is there."""
    import shutil

    import torch

    from daemon.hatch.infer import HatchModel
    from daemon.models.hatch_nets import HatchNetConfig, build_generator
    from training.hatch.evaluate import EvalError, Evaluated, progressive_study

    for folder in ("all", "pose"):  # two of the five, out of order on disk
        shutil.copytree(FIXTURE, tmp_path / folder)
    torch.manual_seed(0)
    cfg = HatchNetConfig(variant="dm", ngf=8, depth=4, head="tam")
    card = {"input_size": 64, "net": cfg.as_dict()}
    results = [Evaluated(n, "t", HatchModel(build_generator(cfg), cfg, card)) for n in ("A", "B")]
    text, grid = progressive_study(results, tmp_path, limit=3)
    head, _, row_a, row_b = text.splitlines()
    assert head == "| Model | POSE (n=3) | ALL (n=3) |"
    assert row_a.startswith("| A | ") and row_b.startswith("| B | ") and row_a.count(" / ") == 4
    assert set(results[0].metrics["progressive"]) == {"POSE", "ALL"}
    assert results[1].metrics["progressive"]["ALL"]["heldout_samples"] == 3
    # 2 samples per set under one header; a side label column, IN | A | B | GT
    assert grid.shape == (28 + 2 * 2 * 68, 120 + 4 * 68, 3)
    with pytest.raises(EvalError, match="synth-progressive"):
        progressive_study(results, tmp_path / "nothing", limit=3)


def test_hatch_eval_training_curves_of_gan_and_l1_only_runs(tmp_path: Path) -> None:
    """`--curves`: a GAN run gets a second panel for its adversarial terms; an L1-only run
    (the same-size baseline) has none, so its plot is one panel, not an empty second one."""
    from training.hatch.evaluate import plot_curves

    def run(name: str, gan: bool) -> Path:
        rows = []
        for i in range(1, 40):
            row = {"iter": i, "stage_max_solids": 1 + i // 10, "l1/l1": 1.0 / i}
            if gan:
                row |= {"gan/l1": 1.2 / i, "gan/d": 0.5, "gan/g_adv": 0.7}
            rows.append(json.dumps(row))
        path = tmp_path / f"{name}.jsonl"
        path.write_text("\n".join(rows) + "\n")
        return plot_curves(path, tmp_path / f"{name}.png")

    gan, l1 = (cv2.imread(str(run(n, g))) for n, g in (("gan", True), ("l1", False)))
    assert gan is not None and l1 is not None
    assert gan.shape[1] > 1.5 * l1.shape[1]  # two panels against one
