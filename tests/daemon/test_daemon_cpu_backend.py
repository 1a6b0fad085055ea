"""The CPU backend choice (daemon/onnx_cache.py `backend_wanted`) and the bf16 path it takes
on CPUs with native bf16: the shipped segmentation and hatching nets give the fp32 answer
within bf16's precision, the daemon reports the backend, and a bad setting falls back."""

from __future__ import annotations

import importlib.util
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from daemon_harness import start_daemon, stop_daemon

from daemon import cli, device, onnx_cache, weights
from daemon.client import Client
from daemon.hatch.infer import HatchModel
from daemon.imageio import load_image, to_gray_on_white
from daemon.vector.segment import Segmenter

ROOT = weights.WEIGHTS_DIR.parents[1]
SAMPLES = ROOT / "samples" / "lines"
needs_seg = pytest.mark.skipif(
    not (weights.WEIGHTS_DIR / "seg.pt").exists(), reason="no seg weights"
)
needs_dm = pytest.mark.skipif(
    not (weights.WEIGHTS_DIR / "hatch_dm.pt").exists(), reason="no hatch_dm weights"
)


@pytest.mark.parametrize(
    ("setting", "native", "expected"),
    [
        ("auto", True, "bf16"),
        ("auto", False, "onnx"),
        ("onnx", True, "onnx"),
        ("torch", True, "torch"),
        ("bf16", False, "bf16"),
        (" BF16 ", False, "bf16"),
    ],
)
def test_backend_follows_the_setting_and_the_cpu(
    monkeypatch: pytest.MonkeyPatch, setting: str, native: bool, expected: str
) -> None:
    monkeypatch.setenv("DHI_TEST_BACKEND", setting)
    monkeypatch.setattr(device, "cpu_bf16_native", lambda: native)
    assert onnx_cache.backend_wanted("DHI_TEST_BACKEND") == expected


def test_hatching_takes_onnx_runtime_on_auto_even_with_native_bf16(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # the hatching nets run at their own 128² scale, where ONNX Runtime is faster end to end
    monkeypatch.setattr(device, "cpu_bf16_native", lambda: True)
    monkeypatch.setenv("DHI_TEST_BACKEND", "auto")
    assert onnx_cache.backend_wanted("DHI_TEST_BACKEND", native_bf16_wins=False) == "onnx"
    assert onnx_cache.backend_wanted("DHI_TEST_BACKEND") == "bf16"  # the segmentation net's
    monkeypatch.setenv("DHI_TEST_BACKEND", "bf16")
    assert onnx_cache.backend_wanted("DHI_TEST_BACKEND", native_bf16_wins=False) == "bf16"


def test_an_unknown_backend_setting_warns_and_means_auto(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setenv("DHI_TEST_BACKEND", "tpu")
    monkeypatch.setattr(device, "cpu_bf16_native", lambda: False)
    with caplog.at_level(logging.WARNING, logger="dhi.backend"):
        assert onnx_cache.backend_wanted("DHI_TEST_BACKEND") == "onnx"
    assert "DHI_TEST_BACKEND='tpu'" in caplog.text and "auto" in caplog.text


def test_the_choice_finds_onnx_runtime_without_importing_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """`info` asks on the socket loop; importing onnx there took seconds on a busy machine
    (a CI run timed out on the first `info`). Without the package, eager torch."""
    code = (
        "import os, sys; os.environ['DHI_X'] = 'onnx'; from daemon import onnx_cache; "
        "print(onnx_cache.backend_wanted('DHI_X'), 'onnx' in sys.modules, "
        "'onnxruntime' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True
    )
    assert out.stdout.split() == ["onnx", "False", "False"]
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda n, *a: None if n == "onnxruntime" else real(n, *a)
    )
    monkeypatch.setenv("DHI_TEST_BACKEND", "onnx")
    assert onnx_cache.backend_wanted("DHI_TEST_BACKEND") == "torch"


def test_the_cpu_probe_answers_a_bool() -> None:
    assert device.cpu_bf16_native() in (True, False)


def drawing(name: str, side: int = 160) -> np.ndarray:
    grey = to_gray_on_white(load_image(SAMPLES / name))
    return np.ascontiguousarray(grey[:side, :side])


@needs_seg
def test_bf16_segmenter_gives_the_fp32_labels(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DHI_SEG_BACKEND", "bf16")
    bf16 = Segmenter.load()
    monkeypatch.setenv("DHI_SEG_BACKEND", "onnx")
    fp32 = Segmenter.load()
    assert bf16.backend == bf16.card["backend"] == "torch-cpu-bf16" and bf16.session is None
    conv = next(m for m in bf16.model.modules() if isinstance(m, torch.nn.Conv2d))
    assert conv.weight.dtype == torch.bfloat16
    assert conv.weight.is_contiguous(memory_format=torch.channels_last)
    for name in ("doodle_4_pen4.png", "hershey_6_pen4.png"):
        gray = drawing(name)
        ref, low = fp32.predict(gray), bf16.predict(gray)
        assert low.dtype == np.float32 and low.shape == ref.shape
        assert np.allclose(low.sum(axis=0), 1.0, atol=1e-4)  # softmax in fp32
        # bf16 keeps 8 bits of mantissa: probabilities agree to a few 1e-2 (measured 0.047 at
        # worst over the sample pages), so labels agree wherever fp32's choice is clear. The
        # shipped net leaves exact ties on a stroke's rim: MWX weighs a pixel by the larger of
        # its true and its predicted class's weight, so its loss jumps where the prediction
        # turns from paper to vertex, and training parks doubtful pixels right on that tie
        # (p 0.4995 / 0.4994 in fp32, which rounding breaks either way). Labels agree on
        # 99.5-100 % of each sample page; the graph stage reads vertices above 0.55 (the
        # card's threshold), where the two precisions agree.
        np.testing.assert_allclose(low, ref, rtol=0, atol=0.08)
        top2 = np.sort(ref, axis=0)[-2:]
        clear = top2[1] - top2[0] > 0.1
        assert (low.argmax(0) == ref.argmax(0))[clear].all()
        assert (low.argmax(0) == ref.argmax(0)).mean() > 0.995
    # A batch runs in bf16 too and gives each image what it gets alone.
    a, b = drawing("doodle_4_pen4.png"), drawing("hershey_6_pen4.png")
    batched = bf16.predict_batch([a, b])
    np.testing.assert_allclose(batched[1], bf16.predict(b), rtol=0, atol=2e-2)


@needs_dm
def test_bf16_hatching_model_gives_the_fp32_sketch() -> None:
    state, card = weights.load_state("hatch_dm")
    fp32, low = HatchModel.from_state(state, card), HatchModel.from_state(state, card)
    low.use_cpu_bf16()
    assert low.backend == "torch-cpu-bf16"
    s = fp32.size
    rng = np.random.default_rng(0)
    x = [rng.uniform(-1, 1, (2, c, s, s)).astype(np.float32) for c in (1, 1, 4)]
    ref, got = fp32.run(*x, [1, 2]), low.run(*x, [1, 2])
    for k in ref:
        assert got[k].dtype == np.float32 and got[k].shape == ref[k].shape
        np.testing.assert_allclose(got[k], ref[k], rtol=0, atol=6e-2)
    assert float(np.abs(got["sketch"] - ref["sketch"]).mean()) < 2e-3
    # The seed still reaches the dropout layers in bf16.
    assert not np.allclose(low.run(*x, [3, 4])["tones"], got["tones"], atol=1e-3)


@needs_seg
def test_a_bf16_daemon_says_so_and_vectorises(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = start_daemon(tmp_path, "--workers", "1", env={"DHI_SEG_BACKEND": "bf16"})
    try:
        gray = to_gray_on_white(load_image(SAMPLES / "hershey_6_pen4.png"))
        with Client(d.endpoint, timeout=180) as c:
            backends = c.info()["backends"]
            res = c.call("vectorise", {}, [("image", gray[:, :, None])])
        assert cli.main(["info", "--endpoint", d.endpoint]) == 0
    finally:
        stop_daemon(d)
    assert backends["segmentation"] == "torch-cpu-bf16" and backends["hatching"] == "onnxruntime"
    assert "backends: segmentation torch-cpu-bf16, hatching onnxruntime" in capsys.readouterr().out
    assert res.result["info"]["backend"] == "torch-cpu-bf16"
    assert len(res.result["vertices"]) >= 2 and len(res.result["edges"]) >= 1
