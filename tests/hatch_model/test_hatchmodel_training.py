"""Training on the committed SHAD3S fixture: data, a real loss-lowering step, resume, export."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from training.hatch.config import ConfigError, TrainConfig, load_config
from training.hatch.dataset import Shad3sDataset
from training.hatch.train import Trainer

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "shad3s"
TINY = {"variant": "dm", "ngf": 8, "ndf": 8, "depth": 4}


def tiny_config(**kw) -> TrainConfig:
    base = dict(
        data=str(FIXTURE),
        size=64,
        batch=2,
        iterations=4,
        model=dict(TINY),
        log_every=2,
        sample_every=0,
        ckpt_every=0,
        threads=1,
        curriculum=[1, 2, 3, 4, 5, 6],
    )
    base.update(kw)
    return TrainConfig.from_dict(base)


def test_hatchmodel_dataset_reads_the_format() -> None:
    data = Shad3sDataset(FIXTURE, "train", size=64, masks=True)
    assert len(data) > 0 and data.available_subsets()[0] == 1
    s = data.load(0, rng=np.random.default_rng(0))
    assert s["cnt"].shape == (1, 64, 64) and s["ill"].shape == (1, 64, 64)
    assert s["tex"].shape == (4, 64, 64) and s["masks"].shape == (4, 64, 64)
    for v in s.values():
        assert v.dtype == np.float32 and v.min() >= -1.0 and v.max() <= 1.0
    # "aligned" windows are the ones the sketch was rendered from: its strokes are the
    # nested textures' strokes (outside the contour lines)
    from daemon.hatch.infer import from_unit

    native = Shad3sDataset(FIXTURE, "train", size=128).load(0)  # the fixture's own size
    sk, cnt = from_unit(native["sk"][0]) < 128, from_unit(native["cnt"][0]) < 128
    darkest = np.minimum.accumulate(from_unit(native["tex"]), axis=0)[3] < 128
    hatch = sk & ~cnt
    assert hatch.sum() > 0 and (hatch & darkest).sum() >= 0.9 * hatch.sum()
    # "random" windows are independent random crops: two draws differ
    rnd = Shad3sDataset(FIXTURE, "train", size=64, texture_windows="random")
    a = rnd.load(0, rng=np.random.default_rng(0))["tex"]
    assert not np.array_equal(a, rnd.load(0, rng=np.random.default_rng(1))["tex"])
    assert set(data.indices_upto(1)) < set(range(len(data)))
    held = Shad3sDataset(FIXTURE, "test", size=64)
    assert len(held) > 0 and not {e.id for e in held.entries} & {e.id for e in data.entries}


@pytest.mark.slow  # real training steps
@pytest.mark.parametrize("variant", ["dm", "sp", "se"])
def test_hatchmodel_real_training_steps_lower_the_loss(tmp_path: Path, variant: str) -> None:
    torch.manual_seed(0)
    cfg = tiny_config(model={**TINY, "variant": variant}, lr=1e-3)
    trainer = Trainer(cfg, tmp_path / "run")
    batch = trainer._tensors(trainer.data.batch([0, 1]))
    run = trainer.runs[0]
    first = trainer.step_run(run, batch)
    for _ in range(14):
        last = trainer.step_run(run, batch)
    assert {"d", "g_adv", "l1"} <= set(first)
    assert last["l1"] < first["l1"]
    if variant != "dm":  # the masks' cross-entropy falls too (L1 through tanh once stalled)
        assert last["mask_bce"] < first["mask_bce"]


def test_hatchmodel_tone_labels_rebuild_the_target_exactly() -> None:
    """The tone map rebuilt from the stored masks and diffuse render, drawn by the synthesis's
    own TAM renderer with the sample's texture window, is the target sketch wherever the
    contour leaves the paper untouched (ink is multiplied on top)."""
    from daemon.hatch.tam import tam_render
    from training.hatch.dataset import TONE_IGNORE, read_grey

    data = Shad3sDataset(FIXTURE, "train", size=128, masks=True, tones=True)
    white_cores = 0
    for i in range(0, len(data), 4):
        e = data.entries[i]
        tones = data.load(i)["tones"]
        assert tones.shape == (128, 128) and tones.dtype == np.int64
        cnt = read_grey(e.folder / "cnt.png", 128)
        assert set(np.unique(tones)) <= {0, 1, 2, 3, 4, TONE_IGNORE}
        assert (tones[cnt < 128] == TONE_IGNORE).all()
        drawn = tam_render(
            np.where(tones == TONE_IGNORE, 0, tones).astype(np.uint8),
            data.textures.get(e.texture),
            data.texture_offset(e),
        )
        away = cnt == 255
        sk = read_grey(e.folder / "sk.png", 128)
        # all but a few pixels: the synthesis took N·L of rim and crease pixels from their
        # neighbours before thresholding, which the stored diffuse render does not show
        assert np.mean(drawn[away] != sk[away]) < 1e-3, e.id
        hi = read_grey(e.folder / "hi.png", 128) < 128
        white_cores += int(((tones == 0) & hi).sum())
    assert white_cores > 0  # the paper core of highlights, which no mask holds, is labelled


@pytest.mark.slow  # real training steps
def test_hatchmodel_tone_loss_trains_the_tam_head(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = {**TINY, "variant": "sp", "head": "tam"}
    trainer = Trainer(tiny_config(model=model, lr=1e-3, lambda_tone=10.0), tmp_path / "run")
    batch = trainer._tensors(trainer.data.batch([0, 1]))
    assert batch["tones"].shape == (2, 64, 64) and batch["tones"].dtype == torch.int64
    run = trainer.runs[0]
    first = trainer.step_run(run, batch)
    for _ in range(14):
        last = trainer.step_run(run, batch)
    assert last["tone_xent"] < first["tone_xent"] and last["l1"] < first["l1"]
    with pytest.raises(ConfigError, match="lambda_tone"):
        tiny_config(lambda_tone=1.0)  # the direct head has no tones to score


def test_hatchmodel_gan_losses_match_hand_computed_values(tmp_path: Path) -> None:
    logits = torch.tensor([[0.0, 2.0], [-1.0, 0.5]])
    vanilla = Trainer(tiny_config(), tmp_path / "a")
    # BCE with logits against "real": mean of log(1 + e^-x)
    want = np.mean([np.log1p(np.exp(-v)) for v in (0.0, 2.0, -1.0, 0.5)])
    assert float(vanilla.gan_loss(logits, True)) == pytest.approx(want, rel=1e-6)
    ls = Trainer(tiny_config(gan_mode="lsgan"), tmp_path / "b")
    assert float(ls.gan_loss(logits, True)) == pytest.approx((1 + 1 + 4 + 0.25) / 4)
    assert float(ls.gan_loss(logits, False)) == pytest.approx((0 + 4 + 1 + 0.25) / 4)
    with pytest.raises(ConfigError, match="gan_mode"):
        tiny_config(gan_mode="wgan")


@pytest.mark.slow  # real training steps
def test_hatchmodel_lsgan_steps_lower_the_loss(tmp_path: Path) -> None:
    torch.manual_seed(0)
    trainer = Trainer(tiny_config(gan_mode="lsgan", lr=1e-3), tmp_path / "run")
    batch = trainer._tensors(trainer.data.batch([0, 1]))
    run = trainer.runs[0]
    first = trainer.step_run(run, batch)
    for _ in range(14):
        last = trainer.step_run(run, batch)
    assert last["l1"] < first["l1"] and np.isfinite(last["d"]) and np.isfinite(last["g_adv"])


def test_hatchmodel_curriculum_goes_from_one_to_six_solids(tmp_path: Path) -> None:
    trainer = Trainer(tiny_config(iterations=60), tmp_path / "run")
    stages = []
    for it in (0, 15, 30, 59):
        trainer.iteration = it
        stages.append(trainer.stage())
        assert all(trainer.data.entries[i].subset <= stages[-1] for i in trainer.pool())
    assert stages[0] == 1 and stages[-1] == 6 and stages == sorted(stages)


@pytest.mark.slow  # trains, resumes, exports to fp16 and ONNX
def test_hatchmodel_checkpoint_resumes_and_exports(tmp_path: Path) -> None:
    out = tmp_path / "run"
    cfg = tiny_config(baseline=True, sample_every=2, ckpt_every=2)
    t1 = Trainer(cfg, out)
    t1.cfg.iterations = 2
    t1.train(show_progress=False)
    assert (out / "ckpt_last.pt").exists() and list((out / "samples").glob("*.png"))
    t2 = Trainer(tiny_config(baseline=True), out)
    t2.resume(out / "ckpt_last.pt")
    assert t2.iteration == 2 and [r.name for r in t2.runs] == ["gan", "l1"]
    t2.train(show_progress=False)
    assert t2.iteration == 4
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert lines[-1]["iter"] == 4 and "l1/l1" in lines[-1] and "gan/g_adv" in lines[-1]

    from daemon.hatch.infer import HatchModel
    from daemon.weights import load_state
    from training.hatch.export import export

    wdir = tmp_path / "weights"
    card_path = export(out / "ckpt_last.pt", "hatch_dm", weights_dir=wdir, command="test")
    card = json.loads(card_path.read_text())
    assert card["dtype"] == "float16" and card["net"]["ngf"] == 8 and card["sha256"]
    assert card["data"]["manifest_sha256"] and card["training"]["iterations"] == 4
    state, card2 = load_state("hatch_dm", wdir)
    assert all(v.dtype == torch.float16 for v in state.values() if v.is_floating_point())
    model = HatchModel.from_state(state, card2)
    x = np.ones((1, 1, 64, 64), np.float32)
    t = np.ones((1, 4, 64, 64), np.float32)
    torch_out = model.run(x, x, t, None)["sketch"]
    from daemon.hatch.infer import export_onnx

    model.use_onnx(str(export_onnx(model.gen, tmp_path / "g.onnx", 64)), threads=1)
    onnx_out = model.run(x, x, t, None)["sketch"]
    assert np.abs(torch_out - onnx_out).max() < 1e-3  # the ONNX copy is the same network
    noisy = model.run(x, x, t, 5)["sketch"]
    assert noisy.shape == torch_out.shape


def test_hatchmodel_config_errors_are_specific(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown config keys"):
        TrainConfig.from_dict({"sizee": 3})
    with pytest.raises(ConfigError, match="multiple of"):
        tiny_config(size=70)
    with pytest.raises(ConfigError, match="not found"):
        load_config("no-such-config")
    bad = tmp_path / "bad.toml"
    bad.write_text("size = [")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    for name in ("cpu", "gpu", "ddp"):
        assert load_config(name).net().variant == "dm"


def tiny_toml(path: Path, iterations: int, variant: str) -> Path:
    """A config file for real training processes on the fixture: tiny nets, every iteration
    logged, checkpoints only at the end (or when stopped)."""
    path.write_text(
        f'data = "{FIXTURE}"\nsize = 64\nbatch = 2\niterations = {iterations}\nlog_every = 1\n'
        'sample_every = 0\nckpt_every = 0\nckpt_minutes = 60\nthreads = 1\ndevice = "cpu"\n'
        f'[model]\nvariant = "{variant}"\nngf = 8\nndf = 8\ndepth = 4\n'
    )
    return path


@pytest.mark.slow  # a real training process, stopped by a signal and resumed
def test_hatchmodel_sigterm_stops_after_an_iteration_and_the_run_resumes(tmp_path: Path) -> None:
    import signal
    import subprocess
    import time

    config = tiny_toml(tmp_path / "tiny.toml", iterations=100000, variant="dm")
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "training.hatch.train", "--config", str(config), "--out", str(out)]
    cmd.append("--no-progress")
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    metrics = out / "metrics.jsonl"
    deadline = time.monotonic() + 120
    while not (metrics.exists() and len(metrics.read_text().splitlines()) >= 3):
        assert proc.poll() is None and time.monotonic() < deadline, "training did not start"
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "stopped at iteration" in err and "rerun the same command to resume" in err
    done = int(err.split("stopped at iteration ")[1].split()[0])
    ckpt = torch.load(out / "ckpt_last.pt", map_location="cpu", weights_only=False)
    assert ckpt["iteration"] == done >= 3  # saved with the last finished iteration, not older
    logged = [json.loads(x)["iter"] for x in metrics.read_text().splitlines()]
    assert logged[-1] == done  # nothing logged that the checkpoint does not hold

    again = subprocess.run(
        [*cmd, "--iterations", str(done + 2)], capture_output=True, text=True, timeout=120
    )
    assert again.returncode == 0, again.stderr
    assert f"resumed {out / 'ckpt_last.pt'} at iteration {done}" in again.stderr
    assert json.loads(metrics.read_text().splitlines()[-1])["iter"] == done + 2


@pytest.mark.slow  # two real processes under torchrun (gloo): the ddp.toml code path on a CPU
def test_hatchmodel_ddp_with_torchrun_on_two_cpu_processes(tmp_path: Path) -> None:
    import os
    import subprocess

    config = tiny_toml(tmp_path / "tiny-ddp.toml", iterations=3, variant="sp")
    out = tmp_path / "run"
    torchrun = Path(sys.executable).with_name("torchrun")
    cmd = [str(torchrun), "--standalone", "--nproc-per-node", "2", "-m", "training.hatch.train"]
    proc = subprocess.run(
        [*cmd, "--config", str(config), "--out", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = torch.load(out / "ckpt_last.pt", map_location="cpu", weights_only=False)
    assert ckpt["iteration"] == 3
    # Rank 0 alone logs and saves; the weights it saved are plain (no DDP "module." prefix).
    logged = [json.loads(x)["iter"] for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert logged == sorted(set(logged)) and logged[-1] == 3
    assert not any(k.startswith("module.") for k in ckpt["runs"]["gan"]["gen"])


@pytest.mark.slow  # the single-GPU recipe's config and script, on a machine without a GPU
def test_hatchmodel_gpu_config_on_a_cpu(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """No GPU here: the gpu config and `train_gpu.sh` say so and what to do; the same config
    with `--device cpu` trains (GAN and its L1 twin, channels-last, batch 16) and resumes."""
    import os
    import subprocess

    from daemon.cli import main

    if torch.cuda.is_available():
        pytest.skip("a CUDA GPU is visible: this test is about a machine without one")
    argv = ["train-hatch", "--config", "gpu", "--data", str(FIXTURE), "--no-progress"]
    out = tmp_path / "run"
    assert main([*argv, "--out", str(out)]) == 2
    assert "no CUDA GPU is visible" in capsys.readouterr().err
    cmd = [*argv, "--device", "cpu", "--threads", "1", "--out", str(out)]
    assert main([*cmd, "--iterations", "2"]) == 0
    ckpt = torch.load(out / "ckpt_last.pt", map_location="cpu", weights_only=False)
    assert ckpt["iteration"] == 2 and set(ckpt["runs"]) == {"gan", "l1"}
    assert ckpt["config"]["batch"] == 16
    assert main([*cmd, "--iterations", "3"]) == 0
    assert torch.load(out / "ckpt_last.pt", weights_only=False)["iteration"] == 3

    root = Path(__file__).resolve().parents[2]
    script = subprocess.run(
        ["bash", str(root / "training/hatch/train_gpu.sh"), str(FIXTURE), str(tmp_path / "g")],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PY": sys.executable},
    )
    assert script.returncode == 2 and "use --config cpu" in script.stderr


def test_hatchmodel_corrupt_checkpoints_get_clear_errors(tmp_path: Path, capsys) -> None:
    """A corrupt or foreign checkpoint: resuming, evaluating and exporting each say which file
    and what to do, with no traceback (a real torch file that is no checkpoint too)."""
    from daemon.cli import main

    bad = tmp_path / "run" / "ckpt_last.pt"
    bad.parent.mkdir()
    bad.write_bytes(b"\x80not a pickle at all" * 50)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    train = ["train-hatch", "--config", "cpu", "--data", str(FIXTURE), "--iterations", "1"]
    assert main([*train, "--out", str(bad.parent), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "is corrupt or not a checkpoint" in err and "--restart" in err
    for path, needle in ((bad, "corrupt or not a checkpoint"), (foreign, "not a DHI hatching")):
        assert main(["eval-hatch", "--model", f"{path}:gan", "--out", str(tmp_path / "e")]) == 2
        assert needle in capsys.readouterr().err
        assert main(["export-hatch", str(path), "--name", "x"]) == 2
        err = capsys.readouterr().err
        assert needle in err and "Traceback" not in err
