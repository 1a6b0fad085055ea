"""Real (tiny) training runs and the bad-input paths of train-seg / eval-seg / preview-lines."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from daemon.cli import main as dhi
from training.seg.config import ConfigError, from_dict, load_config
from training.seg.train import train

TINY = {
    "run": {"name": "t", "checkpoint_minutes": 0.0, "log_every": 1, "val_every": 1000},
    "net": {"k1": 5, "k2": 3, "d": 2, "r": 1, "width": 4, "max_width": 8},
    "data": {
        "size": 48,
        "crop": 32,
        "epoch_size": 8,
        "val_per_source": 1,
        "workers": 0,
        "freq_samples": 4,
    },
    "optim": {"lr": 0.01, "batch": 4, "steps": 16, "warmup": 1},
}


def tiny(tmp_path: Path, **changes: dict) -> Path:
    data = json.loads(json.dumps(TINY))
    data["run"]["out"] = str(tmp_path / "run")
    for section, values in changes.items():
        data[section].update(values)
    lines = []
    for section, values in data.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
    path = tmp_path / "tiny.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def losses(run: Path) -> list[float]:
    recs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    return [r["loss"] for r in recs if "loss" in r and "val" not in r]


def assert_loss_fell(seen: list[float]) -> None:
    """The last steps' loss is well under the untrained net's first loss, and under the
    first steps' (which already fall fast: the first step alone is about twice the next)."""
    last = sum(seen[-4:]) / 4
    assert last < 0.6 * seen[0] and last < sum(seen[:4]) / 4, seen


@pytest.mark.slow
def test_tiny_training_lowers_the_loss_and_resumes(tmp_path: Path) -> None:
    cfg = load_config(tiny(tmp_path))
    best = train(cfg, quiet=True)
    run = tmp_path / "run"
    seen = losses(run)
    assert len(seen) == 16
    assert_loss_fell(seen)
    assert (run / "best.pt").exists() and (run / "last.pt").exists() and 0 <= best["miou"] <= 1
    assert (run / "val_iou.png").exists() and (run / "val_loss.png").exists()
    # Resuming with more steps continues from step 16, not from scratch.
    cfg.optim.steps = 20
    train(cfg, quiet=True)
    assert len(losses(run)) == 20
    assert torch.load(run / "last.pt", weights_only=True)["step"] == 20


@pytest.mark.slow
def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    good = tiny(tmp_path, optim={"steps": 4})
    assert dhi(["train-seg", "--config", str(good)]) == 0
    # An absurd learning rate blows the weights up: the loss turns inf/NaN within steps.
    bad = tiny(tmp_path, optim={"steps": 40, "lr": 1e30, "clip": 0.0, "warmup": 1})
    assert dhi(["train-seg", "--config", str(bad)]) == 3
    err = capsys.readouterr().err
    assert "the loss became" in err and "last good checkpoint" in err
    kept = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert kept["step"] >= 4 and f"(step {kept['step']})" in err
    assert all(torch.isfinite(t).all() for t in kept["model"].values() if t.is_floating_point())


@pytest.mark.slow
def test_bf16_autocast_training_lowers_the_loss_and_keeps_fp32_weights(tmp_path: Path) -> None:
    train(load_config(tiny(tmp_path, run={"amp": "bf16"})), quiet=True)
    seen = losses(tmp_path / "run")
    assert_loss_fell(seen)
    weights = torch.load(tmp_path / "run" / "last.pt", weights_only=True)["model"]
    assert all(t.dtype in (torch.float32, torch.int64) for t in weights.values())


def test_bf16_run_ends_in_fp32_after_amp_until(tmp_path: Path) -> None:
    """Steps past run.amp_until of the schedule run their forward pass in fp32, and the log
    says which precision each step ran in."""
    train(load_config(tiny(tmp_path, run={"amp": "bf16", "amp_until": 0.5})), quiet=True)
    recs = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    precision = [r["bf16"] for r in recs if "loss" in r and "val" not in r]
    # 16 steps after 1 of warm-up: progress (step - 1) / 15 passes 0.5 at step 9 (0-based),
    # the tenth logged (a step is logged under its count, with the precision it ran in).
    assert precision == [True] * 9 + [False] * 7
    assert all(r["loss"] == r["loss"] for r in recs if "loss" in r)  # finite, not NaN


def test_weight_average_is_what_validation_and_best_pt_see_and_it_resumes(
    tmp_path: Path,
) -> None:
    cfg = load_config(tiny(tmp_path, optim={"steps": 6, "ema": 0.5}, run={"val_every": 6}))
    train(cfg, quiet=True)
    run = tmp_path / "run"
    last = torch.load(run / "last.pt", weights_only=True)
    best = torch.load(run / "best.pt", weights_only=True)
    assert last["ema_decay"] == 0.5 and int(last["ema"]["n_averaged"]) == 6
    averaged = {k.removeprefix("module."): v for k, v in last["ema"].items() if k != "n_averaged"}
    # best.pt (read by export and eval-seg) holds the average, last.pt the raw weights too.
    assert all(torch.equal(best["model"][k], averaged[k]) for k in best["model"])
    assert any(not torch.equal(last["model"][k], averaged[k]) for k in last["model"])
    cfg.optim.steps = 8
    train(cfg, quiet=True)
    assert int(torch.load(run / "last.pt", weights_only=True)["ema"]["n_averaged"]) == 8


def test_validation_on_several_looks_picks_best_pt_on_their_mean(tmp_path: Path) -> None:
    cfg = load_config(
        tiny(
            tmp_path,
            optim={"steps": 4},
            run={"val_every": 2},
            data={"val_looks": ["usual", "faint", "lit"]},
        )
    )
    best = train(cfg, quiet=True)
    recs = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    vals = [r["val"] for r in recs if "val" in r]
    assert len(vals) == 2
    for v in vals:
        looks = v["looks"]
        assert list(looks) == ["usual", "faint", "lit"]
        assert v["miou"] == pytest.approx(sum(m["miou"] for m in looks.values()) / 3)
        assert v["images"] == 3 * looks["usual"]["images"] == 9
        # The looks are different pages of the same drawings, not copies of one set.
        assert len({m["xent"] for m in looks.values()}) == 3
    assert best["miou"] == max(v["miou"] for v in vals)
    assert (tmp_path / "run" / "val_iou.png").exists()


def test_bad_configs_name_the_problem(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(ConfigError, match="cannot take a 32-px input"):
        from_dict({**TINY, "net": {"k1": 7, "k2": 3, "d": 4, "r": 3, "padded": False}})
    with pytest.raises(ConfigError, match="unknown key net.depth"):
        from_dict({"net": {"depth": 4}})
    with pytest.raises(ConfigError, match="must be int"):
        from_dict({"net": {"k1": "7"}})
    with pytest.raises(ConfigError, match="val_per_source = 0"):
        from_dict({"data": {"val_per_source": 0}})
    with pytest.raises(ConfigError, match="faint_ink = 1.5 is a share"):
        from_dict({"data": {"faint_ink": 1.5}})
    for looks in ([], ["usual", "usual"], ["dim"], [3]):
        with pytest.raises(ConfigError, match="data.val_looks = .* must list distinct looks"):
            from_dict({"data": {"val_looks": looks}})
    with pytest.raises(ConfigError, match="run.amp 'fp8' is unknown"):
        from_dict({"run": {"amp": "fp8"}})
    with pytest.raises(ConfigError, match="run.amp_until = 1.5 is a share of the schedule"):
        from_dict({"run": {"amp_until": 1.5}})
    with pytest.raises(ConfigError, match="optim.ema = 1.0 is a decay"):
        from_dict({"optim": {"ema": 1.0}})
    with pytest.raises(ConfigError, match="uneven_light = -0.1 is a share"):
        from_dict({"data": {"uneven_light": -0.1}})
    assert dhi(["train-seg", "--config", str(tmp_path / "none.toml")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "broken.toml").write_text("[net\nk1 = 7")
    assert dhi(["train-seg", "--config", str(tmp_path / "broken.toml")]) == 2
    assert "not valid TOML" in capsys.readouterr().err
    impossible = tiny(tmp_path, net={"d": 6})
    assert dhi(["train-seg", "--config", str(impossible)]) == 2
    assert "cannot take a 32-px input" in capsys.readouterr().err


def test_eval_and_preview_refuse_bad_inputs(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x00garbage")
    assert dhi(["eval-seg", str(corrupt), "--out", str(tmp_path / "e")]) == 2
    assert "corrupt" in capsys.readouterr().err
    assert dhi(["eval-seg", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "e")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert dhi(["eval-seg", "--per-source", "0", "--out", str(tmp_path / "e")]) == 2
    assert "empty" in capsys.readouterr().err
    assert dhi(["preview-lines", "--sources", "quickdraw", "--out", str(tmp_path / "p.png")]) == 2
    assert "unknown" in capsys.readouterr().err


def test_corrupt_last_checkpoint_is_a_clear_stop(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    cfg = tiny(tmp_path)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "last.pt").write_bytes(b"half a file")
    assert dhi(["train-seg", "--config", str(cfg)]) == 3
    err = capsys.readouterr().err
    assert "corrupt" in err and "--fresh" in err


@pytest.mark.slow
def test_ddp_with_torchrun_on_two_cpu_processes(tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    cfg = tiny(tmp_path, optim={"steps": 4})
    torchrun = Path(sys.executable).with_name("torchrun")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [str(torchrun), "--standalone", "--nproc-per-node", "2", "-m", "training.seg.train"]
    proc = subprocess.run(
        [*cmd, "--config", str(cfg)], capture_output=True, text=True, timeout=240, env=env
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    ck = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert ck["step"] == 4
    # Two ranks split each 8-sample epoch: one batch of 4 each per epoch.
    assert ck["epoch"] >= 3


@pytest.mark.slow
def test_sigterm_to_the_whole_process_group_saves_and_stops(tmp_path: Path) -> None:
    """A scheduler's (or `pkill -f`'s) SIGTERM reaches the data workers too: the run must still
    save last.pt and stop cleanly, not die with "DataLoader worker killed"."""
    import os
    import signal
    import subprocess
    import sys
    import time

    cfg = tiny(tmp_path, optim={"steps": 100000}, data={"workers": 1})
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "daemon.cli", "train-seg", "--config", str(cfg)],
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,
    )
    log = tmp_path / "run" / "metrics.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and not (log.exists() and len(log.read_text().splitlines()) > 3):
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-2000:]
    assert "stopping at step" in err and "killed by signal" not in err
    assert torch.load(tmp_path / "run" / "last.pt", weights_only=True)["step"] > 3


def test_eval_seg_scores_the_shipped_weights_by_name(tmp_path: Path) -> None:
    """`dhi eval-seg seg`: the shipped net in fp32, whatever backend the daemon would pick
    (bf16 on a CPU with native bf16 had crashed it: float inputs against bf16 weights)."""
    import json

    out = tmp_path / "e"
    assert dhi(["eval-seg", "seg", "--per-source", "1", "--grid", "0", "--out", str(out)]) == 0
    ev = json.loads((out / "metrics.json").read_text())
    assert ev["models"][0]["origin"] == "weights:seg"
    assert 0.5 < ev["models"][0]["metrics"]["all"]["miou"] <= 1.0
    faint = tmp_path / "f"
    args = ["eval-seg", "seg", "--per-source", "1", "--grid", "0", "--faint-ink", "1"]
    assert dhi([*args, "--out", str(faint)]) == 0
    fv = json.loads((faint / "metrics.json").read_text())
    assert fv["faint_ink"] == 1.0 and "faint ink" in (faint / "table.md").read_text()
    assert dhi([*args[:-1], "1.5", "--out", str(faint)]) == 2
    lit = tmp_path / "l"
    args = ["eval-seg", "seg", "--per-source", "1", "--grid", "0", "--uneven-light", "1"]
    assert dhi([*args, "--out", str(lit)]) == 0
    lv = json.loads((lit / "metrics.json").read_text())
    assert lv["uneven_light"] == 1.0 and "lit unevenly" in (lit / "table.md").read_text()


@pytest.mark.slow
def test_fine_tuning_starts_from_shipped_weights_and_records_them(tmp_path: Path) -> None:
    # A clean checkout has the shipped weights, not the run that made them: a run may start
    # from a weights file beside its card, and the new card names the weights it started from.
    from training.seg import checkpoint
    from training.seg.export import export

    first = load_config(tiny(tmp_path, optim={"steps": 6}))
    train(first, quiet=True)
    shipped = export(tmp_path / "run" / "best.pt", "tinyseg", None, "tiny", tmp_path / "w")
    init = checkpoint.load_init(tmp_path / "w" / "tinyseg.pt")
    best = torch.load(tmp_path / "run" / "best.pt", weights_only=True)
    trained = best["model"]
    # The card names the commit the run trained at, recorded in its checkpoints at the start.
    assert shipped["commit"] == best["commit"] != "" and shipped["card_commit"]
    for key, value in trained.items():
        if value.is_floating_point():
            assert torch.allclose(init["model"][key], value, atol=1e-2, rtol=1e-2), key
    ft_dir = tmp_path / "ft"
    ft_dir.mkdir()
    second = load_config(
        tiny(ft_dir, run={"init_from": str(tmp_path / "w" / "tinyseg.pt")}, optim={"steps": 2})
    )
    train(second, quiet=True)
    card = export(ft_dir / "run" / "best.pt", "tinyseg2", None, "tiny ft", tmp_path / "w")
    assert card["init_from"]["sha256"] == shipped["sha256"]
    assert card["init_from"]["command"] == "tiny"
    # Shipped over the weights it started from (as a new daemon/weights/seg.pt is), the card
    # still names those weights, not itself.
    over = export(ft_dir / "run" / "best.pt", "tinyseg", None, "tiny ft", tmp_path / "w")
    assert over["init_from"]["sha256"] == shipped["sha256"] != over["sha256"]
    assert over["init_from"]["command"] == "tiny"
    (tmp_path / "w" / "tinyseg.pt").write_bytes(b"broken")
    with pytest.raises(checkpoint.CheckpointError, match="shipped weights"):
        checkpoint.load_init(tmp_path / "w" / "tinyseg.pt")


def test_git_commit_says_when_the_code_differs_from_it(tmp_path: Path) -> None:
    import subprocess

    from training.provenance import git_commit

    assert git_commit(tmp_path) == "unknown"  # no checkout here

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-c", "user.name=t", "-c", "user.email=t@t", *args],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()

    git("init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    git("add", "a.py")
    git("commit", "-qm", "one")
    head = git("rev-parse", "HEAD")
    assert git_commit(tmp_path) == head
    (tmp_path / "new.py").write_text("")  # untracked files are not the run's code
    assert git_commit(tmp_path) == head
    (tmp_path / "a.py").write_text("x = 2\n")
    assert git_commit(tmp_path) == head + "-dirty"
