"""The hatching model and `dhi serve --device`: the half-precision path a CUDA device takes,
exercised on the CPU (torch runs fp16 convolutions there too), and the warm-up hook.
There is no GPU here; what these tests cover is the dtype plumbing: weights, inputs and
seeded dropout masks converted, outputs back to fp32, the same result within fp16 error."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from daemon import device, weights
from daemon.hatch.infer import HatchModel

pytestmark = pytest.mark.skipif(
    not (weights.WEIGHTS_DIR / "hatch_dm.pt").exists(), reason="no hatch_dm weights"
)


def load() -> HatchModel:
    state, card = weights.load_state("hatch_dm")
    return HatchModel.from_state(state, card)


def test_fp16_generator_matches_fp32_within_half_precision():
    fp32, fp16 = load(), load()
    fp16.to_device("cpu", torch.float16)
    assert next(fp16.gen.parameters()).dtype == torch.float16
    assert fp16.backend == "torch-cpu-fp16" and fp32.backend == "torch"
    s = fp32.size
    rng = np.random.default_rng(0)
    x = [rng.uniform(-1, 1, (2, c, s, s)).astype(np.float32) for c in (1, 1, 4)]
    ref, half = fp32.run(*x, [1, 2]), fp16.run(*x, [1, 2])
    assert set(ref) == set(half)
    for k in ref:
        assert half[k].dtype == np.float32 and half[k].shape == ref[k].shape
        # fp16 has an 11-bit mantissa: outputs in [-1, 1] agree to a few 1e-3 (measured 2e-3)
        np.testing.assert_allclose(half[k], ref[k], rtol=0, atol=2e-2)
    # The seed still matters in fp16 (the dropout masks reached the device's dtype).
    assert not np.allclose(fp16.run(*x, [3, 4])["tones"], half["tones"], atol=1e-3)


def test_hatch_registers_a_warm_up_that_runs_on_the_current_device():
    from daemon.hatch import ops as hatch_ops

    assert any(name == "hatch" for name, _ in device._warmups)
    assert device.current() == "cpu"
    timings = device.warm_up()
    assert "hatch" in timings and timings["hatch"] >= 0
    model = hatch_ops.MODELS["dm"]
    assert isinstance(model, HatchModel) and next(model.gen.parameters()).dtype == torch.float32
