"""The SHAD3S networks: channels, shapes, the SE gate, the 70x70 PatchGAN, seeded noise."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from daemon.models.hatch_nets import (
    MASKS,
    Discriminators,
    HatchNetConfig,
    PatchDiscriminator,
    SqueezeExcite,
    UNetGenerator,
    build_generator,
    make_noise,
    noise_layers,
    noise_masks,
)

SMALL = {"ngf": 8, "ndf": 8, "depth": 5}


def inputs(b: int = 2, s: int = 64) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return (
        torch.rand(b, 1, s, s, generator=g) * 2 - 1,
        torch.rand(b, 1, s, s, generator=g) * 2 - 1,
        torch.rand(b, 4, s, s, generator=g) * 2 - 1,
    )


@pytest.mark.parametrize("variant", ["dm", "sp", "se"])
def test_hatchmodel_generator_channels_and_range(variant: str) -> None:
    gen = build_generator(HatchNetConfig(variant=variant, **SMALL)).eval()
    with torch.no_grad():
        out = gen(*inputs())
    assert out["sketch"].shape == (2, 1, 64, 64)
    assert out["sketch"].abs().max() <= 1.0  # tanh: the [-1, 1] grey of the data
    if variant == "dm":
        assert set(out) == {"sketch"}
        assert gen.g.down[0].conv.in_channels == 6  # contour + hint + 4 tone textures
    else:
        assert out["masks"].shape == (2, len(MASKS), 64, 64)
        assert gen.g1.down[0].conv.in_channels == 2  # contour + hint
        assert gen.g2.down[0].conv.in_channels == 8  # 4 masks + 4 textures


def test_hatchmodel_split_masks_are_the_logits_squashed_to_grey() -> None:
    gen = build_generator(HatchNetConfig(variant="sp", **SMALL)).train()
    out = gen(*inputs())
    assert torch.allclose(out["masks"], 2 * torch.sigmoid(out["mask_logits"]) - 1, atol=1e-6)
    with torch.no_grad():
        assert "mask_logits" not in gen.eval()(*inputs())  # inference: masks only


def test_hatchmodel_unet_width_and_depth_configurable() -> None:
    for ngf, depth in ((8, 3), (16, 7)):
        net = UNetGenerator(6, 1, ngf=ngf, depth=depth)
        assert len(net.down) == depth and len(net.up) == depth
        assert net.down[0].conv.out_channels == ngf
        s = 2**depth
        assert net(torch.zeros(1, 6, s, s)).shape == (1, 1, s, s)
    # non-square inputs, as long as both sides are multiples of 2**depth
    net = UNetGenerator(6, 1, ngf=8, depth=4).eval()
    assert net(torch.zeros(1, 6, 32, 80)).shape == (1, 1, 32, 80)


def test_hatchmodel_se_variant_has_gates_dm_has_none() -> None:
    se = build_generator(HatchNetConfig(variant="se", **SMALL))
    sp = build_generator(HatchNetConfig(variant="sp", **SMALL))
    n_se = sum(isinstance(m, SqueezeExcite) for m in se.modules())
    assert n_se == 2 * (SMALL["depth"] - 2)  # every decoder level but innermost/outermost
    assert not any(isinstance(m, SqueezeExcite) for m in sp.modules())
    gate = SqueezeExcite(16)
    x = torch.rand(2, 16, 5, 5)
    y = gate(x)
    ratio = y / x
    # one scale in (0, 1) per channel, constant over space
    assert torch.allclose(ratio, ratio[:, :, :1, :1].expand_as(ratio), atol=1e-5)
    assert (ratio > 0).all() and (ratio < 1).all()


def test_hatchmodel_patchgan_receptive_field_is_70() -> None:
    d = PatchDiscriminator(7, ndf=8, n_layers=3).eval()
    x = torch.zeros(1, 7, 256, 256, requires_grad=True)
    out = d(x)
    assert out.shape[-2:] == (30, 30)  # pix2pix's 30x30 patch logits at 256
    out[0, 0, 15, 15].backward()
    ys, xs = torch.nonzero(x.grad[0].abs().sum(0)).unbind(1)
    assert int(ys.max() - ys.min() + 1) == 70 and int(xs.max() - xs.min() + 1) == 70


def test_hatchmodel_discriminator_conditions() -> None:
    cfg = HatchNetConfig(variant="sp", **SMALL)
    gen, disc = build_generator(cfg), Discriminators(cfg)
    cnt, ill, tex = inputs()
    batch = {"cnt": cnt, "ill": ill, "tex": tex}
    out = gen(cnt, ill, tex)
    assert disc("masks", disc.conditions("masks", batch, out), out["masks"]).shape[1] == 1
    assert disc("sketch", disc.conditions("sketch", batch, out), out["sketch"]).shape[1] == 1
    dm = Discriminators(HatchNetConfig(variant="dm", **SMALL))
    assert set(dm.d) == {"sketch"} and dm.d["sketch"].net[0].in_channels == 7


def test_hatchmodel_seeded_dropout_noise_is_reproducible() -> None:
    gen = build_generator(HatchNetConfig(variant="dm", dropout=0.5, **SMALL)).eval()
    x = inputs(1)
    layers = noise_layers(gen)
    assert len(layers) == 3

    def run(seed: int | None) -> torch.Tensor:
        masks = None if seed is None else make_noise(gen, 1, 64, 64, seed)
        with torch.no_grad(), noise_masks(gen, masks and [torch.from_numpy(m) for m in masks]):
            return gen(*x)["sketch"]

    a, b, c, mean = run(1), run(1), run(2), run(None)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    assert not torch.equal(a, mean)
    assert torch.equal(mean, run(None))  # masks are removed again after the call
    m = make_noise(gen, 1, 64, 64, 3)[0]
    assert set(np.unique(m)) <= {0.0, 2.0}  # keep / (1 - p)


def test_hatchmodel_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="variant"):
        HatchNetConfig.from_dict({"variant": "xx"})
    with pytest.raises(ValueError, match="depth"):
        HatchNetConfig.from_dict({"depth": 12})


def test_hatchmodel_tam_head_renders_the_tones_of_eq_4_1() -> None:
    from daemon.models.hatch_nets import N_TONES, TonalArtMapHead

    g = torch.Generator().manual_seed(1)
    tex = (torch.rand(1, 4, 8, 8, generator=g) > 0.7).float() * -2 + 1  # binary strokes
    white = torch.ones(1, 1, 8, 8)
    head = TonalArtMapHead()
    nested = torch.cummin((tex + 1) / 2, dim=1).values * 2 - 1
    for k in range(N_TONES):
        logits = torch.full((1, N_TONES, 8, 8), -30.0)
        logits[:, k] = 30.0
        out = head(logits, white, tex)
        want = {0: white, N_TONES - 1: -white}.get(k)
        want = nested[:, k - 1 : k] if want is None else want
        assert torch.allclose(out, want, atol=1e-4)
    # the contour is multiplied on top: ink stays ink whatever the tone
    cnt = white.clone()
    cnt[..., 3, :] = -1.0
    out = head(torch.zeros(1, N_TONES, 8, 8), cnt, tex)
    assert torch.allclose(out[..., 3, :], -torch.ones(1, 1, 8))


@pytest.mark.parametrize("variant", ["dm", "sp"])
def test_hatchmodel_tam_and_direct_heads(variant: str) -> None:
    for head in ("tam", "direct"):
        gen = build_generator(HatchNetConfig(variant=variant, head=head, **SMALL)).eval()
        with torch.no_grad():
            out = gen(*inputs())["sketch"]
        assert out.shape == (2, 1, 64, 64) and out.abs().max() <= 1.0
