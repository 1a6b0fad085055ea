"""The segmentation net and `dhi serve --device`: the half-precision eager path a CUDA device
takes (ONNX Runtime skipped), exercised on the CPU, where torch runs fp16 convolutions too;
the warm-up hook; and `predict_batch` against `predict`. There is no GPU here: what these
tests cover is the dtype and device plumbing and the batching arithmetic."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from daemon import device, weights
from daemon.imageio import load_image, to_gray_on_white
from daemon.vector import segment
from daemon.vector.segment import Segmenter

pytestmark = pytest.mark.skipif(
    not (weights.WEIGHTS_DIR / "seg.pt").exists(), reason="no seg weights"
)
SAMPLES = weights.WEIGHTS_DIR.parents[1] / "samples" / "lines"


def drawing(name: str, h: int = 128, w: int = 128) -> np.ndarray:
    """A crop of a bundled line drawing, grey on white."""
    grey = to_gray_on_white(load_image(SAMPLES / name))
    return np.ascontiguousarray(grey[:h, :w])


def test_fp16_net_matches_fp32_within_half_precision():
    fp32, fp16 = Segmenter.load(), Segmenter.load()
    fp16.to_device("cpu", torch.float16)
    assert next(fp16.model.parameters()).dtype == torch.float16
    assert fp16.backend == "torch-cpu-fp16" and fp16.card["backend"] == "torch-cpu-fp16"
    gray = drawing("doodle_4_pen4.png")
    ref, half = fp32.predict(gray), fp16.predict(gray)
    assert half.dtype == np.float32 and half.shape == ref.shape == (3, 128, 128)
    assert np.allclose(half.sum(axis=0), 1.0, atol=1e-4)  # softmax ran in fp32
    # fp16 keeps 11 bits of mantissa: probabilities agree to a few 1e-3 (measured 2.2e-3 on
    # this crop, 3e-4 to 2.2e-3 over the bundled samples) and the labels almost everywhere.
    np.testing.assert_allclose(half, ref, rtol=0, atol=1e-2)
    assert (half.argmax(0) == ref.argmax(0)).mean() > 0.999
    # Back on the CPU in fp32, ONNX Runtime serves again.
    fp16.to_device("cpu", torch.float32)
    assert fp16.backend == fp32.backend


def test_a_cuda_daemon_skips_onnx_and_runs_fp16(monkeypatch: pytest.MonkeyPatch):
    """What `--device cuda` does to the segmenter, with the device string left at "cpu": the
    ONNX session (a CPU build) is never made, the net follows the daemon's dtype at load."""
    monkeypatch.setattr(device, "is_cuda", lambda: True)
    monkeypatch.setattr(device, "dtype", lambda: torch.float16)
    seg = Segmenter.load()
    assert seg.session is None and seg.backend == "torch-cpu-fp16"
    assert next(seg.model.parameters()).dtype == torch.float16
    seg.warm_up(side=64)
    probs = seg.predict_batch([drawing("hershey_6_pen4.png", 64, 64)])[0]
    assert probs.dtype == np.float32 and probs.shape == (3, 64, 64)


def test_seg_registers_a_warm_up_that_costs_the_cpu_nothing():
    from daemon.vector import graph, ops  # noqa: F401 - importing registers the warm-up

    assert any(name == "seg" for name, _ in device._warmups)
    assert device.current() == "cpu"
    loaded = list(graph._DEFAULT)
    ops._warm_up()  # on the CPU the net stays lazy: nothing loads at worker start
    assert loaded == graph._DEFAULT


def test_predict_batch_equals_predict(monkeypatch: pytest.MonkeyPatch):
    seg = Segmenter.load()
    # 128x128, 120x128 and 128x113 all pad to 128x128 (one forward pass); 100x70 to 112x80.
    grays = [
        drawing("doodle_4_pen4.png"),
        drawing("kanjivg_5_pen8.png", 120, 128),
        drawing("hershey_3_pen2.png", 128, 113),
        drawing("doodle_7_pen8.png", 100, 70),
    ]
    assert {seg.padded_shape(*g.shape) for g in grays[:3]} == {(128, 128)}
    assert segment.padded_shape_for(120, 128) == (128, 128)
    batched = seg.predict_batch(grays)
    for gray, got in zip(grays, batched, strict=True):
        assert got.shape == (3, *gray.shape)
        # Tolerance: a batched convolution may sum in another order (measured: equal).
        np.testing.assert_allclose(got, seg.predict(gray), rtol=0, atol=1e-5)
    # Images above the tile run tiled, alone, and keep their own size.
    monkeypatch.setattr(segment, "TILE", 96)
    monkeypatch.setattr(segment, "TILE_MARGIN", 16)
    assert segment.padded_shape_for(128, 128) is None
    tiled = seg.predict_batch(grays[:1] + grays[3:])
    assert tiled[0].shape == (3, 128, 128) and tiled[1].shape == (3, 100, 70)
    np.testing.assert_allclose(tiled[0], seg.predict(grays[0]), rtol=0, atol=1e-5)
