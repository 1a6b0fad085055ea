"""The (k1 k2 d r) U-Net: sizes, both layouts, impossible configs, BN folding."""

from __future__ import annotations

import pytest
import torch

from daemon.models.seg_unet import NetConfigError, NetSpec, SegUNet, fuse_batchnorm, vanilla_spec


@pytest.mark.parametrize(
    "spec",
    [
        NetSpec(7, 3, 2, 2, width=4, max_width=8),
        NetSpec(7, 3, 2, 2, width=4, max_width=8, padded=False),
        NetSpec(9, 3, 2, 1, width=2, max_width=4, padded=False),
        vanilla_spec(width=2, d=2),
    ],
)
def test_output_has_input_size_at_valid_sizes(spec: NetSpec) -> None:
    net = SegUNet(spec).eval()
    for n in (spec.valid_size(40), spec.valid_size(57)):
        assert spec.sizes(n) is not None
        with torch.no_grad():
            y = net(torch.rand(1, 1, n, n))
        assert y.shape == (1, 3, n, n)


def test_non_square_inputs_work() -> None:
    spec = NetSpec(7, 3, 2, 2, width=2, max_width=4)
    with torch.no_grad():
        assert SegUNet(spec)(torch.rand(2, 1, 32, 48)).shape == (2, 3, 32, 48)


def test_impossible_configs_are_refused_with_a_reason() -> None:
    with pytest.raises(
        NetConfigError, match="cannot take a 100-px input; the nearest size it takes is 112"
    ):
        NetSpec(7, 3, 4, 3).require(100)
    with pytest.raises(NetConfigError, match="odd kernels"):
        NetSpec(6, 3, 4, 3).check()
    with pytest.raises(NetConfigError, match="cannot take a 64-px input"):
        NetSpec(7, 3, 4, 3, padded=False).require(64)  # valid convolutions eat it whole
    with pytest.raises(NetConfigError, match="depth"):
        NetSpec(7, 3, 12, 3).check()


def test_fused_batchnorm_gives_the_same_output() -> None:
    for spec in (
        NetSpec(7, 3, 2, 2, width=4, max_width=8),
        NetSpec(5, 3, 1, 2, width=2, padded=False),
    ):
        net = SegUNet(spec)
        net.train()
        with torch.no_grad():
            for _ in range(3):  # give BatchNorm non-trivial running statistics
                net(torch.rand(2, 1, spec.valid_size(32), spec.valid_size(32)))
        net.eval()
        x = torch.rand(1, 1, spec.valid_size(32), spec.valid_size(32))
        with torch.no_grad():
            want = net(x)
            got = fuse_batchnorm(net)(x)
        assert torch.allclose(want, got, atol=1e-4)
