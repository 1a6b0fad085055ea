"""SHAD3S hatching networks (thesis §4.5-4.6), shared by training and the daemon.

Small named blocks, assembled three ways:

- **DM, the direct model** (Eq. 4.3-4.4): one U-Net maps contour + illumination hint +
  four tone textures (6 channels) to the completed sketch; one PatchGAN judges
  (inputs, sketch) pairs.
- **SP, the split model** (Eq. 4.5-4.6): G1 maps contour + hint (2 channels) to four
  illumination masks (highlight, midtone, shade, shadow); G2 maps the masks + the four
  textures (8 channels) to the sketch. Two PatchGANs.
- **SE**: the split model with squeeze-and-excitation gates on the decoder (as the
  seed code's `UnetGeneratorSE`: GAP -> Linear(C, C/4) -> ReLU -> Linear -> sigmoid on
  every decoder output but the innermost and outermost).

The U-Net follows pix2pix (4x4 stride-2 convolutions, BatchNorm, LeakyReLU 0.2 down,
ReLU up, tanh out) with a configurable width (`ngf`) and depth (number of
downsamplings). Dropout is the generator's only noise source (§4.5); `NoiseDropout`
keeps it reproducible at inference with a seed. Everything works on [-1, 1] tensors,
white paper = +1.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

VARIANTS = ("dm", "sp", "se")
TONES = ("high", "mid", "shade", "shadow")  # the four textured tones of the six-tone scheme
MASKS = ("hi", "mid", "sha", "shw")  # SP's intermediate illumination masks, same order


@dataclass
class HatchNetConfig:
    """Everything needed to rebuild a generator from its weights (stored in the model card)."""

    variant: str = "dm"
    ngf: int = 32  # width of the first U-Net level
    depth: int = 7  # number of 2x downsamplings; inputs are padded to a multiple of 2**depth
    max_mult: int = 8  # channel cap: ngf * max_mult
    dropout: float = 0.2  # the seed code's p (pix2pix used 0.5)
    n_dropout: int = 3  # innermost decoder levels that carry dropout noise
    ndf: int = 32  # PatchGAN width
    # "tam": the sketch generator ends in the tonal-art-map head (per-pixel tone
    # probabilities composited with the input textures, Eq. 4.1); "direct": a tanh image,
    # as in pix2pix and the seed code
    head: str = "direct"
    d_layers: int = 3  # 3 strided layers = the 70x70 PatchGAN
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> HatchNetConfig:
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        cfg = cls(**known)
        if cfg.variant not in VARIANTS:
            raise ValueError(
                f"unknown hatching variant {cfg.variant!r}; expected one of {VARIANTS}"
            )
        if not 2 <= cfg.depth <= 9:
            raise ValueError(f"U-Net depth must be in [2, 9], got {cfg.depth}")
        if cfg.head not in ("tam", "direct"):
            raise ValueError(f'head must be "tam" or "direct", got {cfg.head!r}')
        if cfg.ngf < 4:
            raise ValueError(f"U-Net width ngf must be >= 4, got {cfg.ngf}")
        return cfg

    @property
    def multiple(self) -> int:
        return 2**self.depth


# ---- noise --------------------------------------------------------------------------------


class NoiseDropout(nn.Module):
    """Dropout as the generator's noise (§4.5).

    Training: ordinary dropout. Inference: off unless a keep-mask (already divided by
    1 - p) is set through `noise_masks`, so the same seed gives the same variation in
    torch and in the ONNX export (where the masks are graph inputs).
    """

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = p
        self.mask: torch.Tensor | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.p <= 0:
            return x
        if self.training:
            return F.dropout(x, self.p, training=True)
        if self.mask is None:
            return x
        return x * self.mask


def noise_layers(model: nn.Module) -> list[tuple[NoiseDropout, int, int]]:
    """Every NoiseDropout of a generator with (channels, downscale factor), in call order."""
    found = []
    for unet in (m for m in model.modules() if isinstance(m, UNetGenerator)):
        for j, block in enumerate(unet.up):
            if isinstance(block.noise, NoiseDropout):
                factor = 2 ** (unet.depth - 1 - j)
                found.append((block.noise, block.conv.out_channels, factor))
    return found


def make_noise(
    model: nn.Module,
    batch: int,
    h: int,
    w: int,
    seed: int,
    layers: list[tuple[NoiseDropout, int, int]] | None = None,
) -> list[np.ndarray]:
    """Seeded keep-masks for every noise layer of `model` at padded input size h x w
    (`layers`: `noise_layers(model)` when the caller keeps it, as walking the modules costs
    about as much as drawing the masks)."""
    rng = np.random.default_rng(seed)
    masks = []
    for layer, c, f in noise_layers(model) if layers is None else layers:
        keep = rng.random((batch, c, h // f, w // f)) >= layer.p
        masks.append((keep / (1.0 - layer.p)).astype(np.float32))
    return masks


@contextmanager
def noise_masks(model: nn.Module, masks: list[torch.Tensor] | None) -> Iterator[None]:
    """Apply explicit dropout keep-masks (eval mode); None leaves the noise off."""
    layers = [layer for layer, _, _ in noise_layers(model)]
    if masks is not None:
        if len(masks) != len(layers):
            raise ValueError(f"{len(layers)} noise layers, but {len(masks)} masks")
        for layer, m in zip(layers, masks, strict=True):
            layer.mask = m
    try:
        yield
    finally:
        for layer in layers:
            layer.mask = None


# ---- U-Net blocks -------------------------------------------------------------------------


class SqueezeExcite(nn.Module):
    """Channel gate: global average pool -> bottleneck MLP -> sigmoid scale (Hu et al.)."""

    def __init__(self, channels: int, reduction: int = 4) -> None:
        super().__init__()
        hidden = max(1, channels // reduction)
        self.fc1 = nn.Linear(channels, hidden)
        self.fc2 = nn.Linear(hidden, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        w = x.mean(dim=(2, 3))
        w = torch.sigmoid(self.fc2(F.relu(self.fc1(w))))
        return x * w[:, :, None, None]


class DownBlock(nn.Module):
    """Encoder level: [LeakyReLU] -> 4x4 conv stride 2 -> [BatchNorm]."""

    def __init__(self, cin: int, cout: int, outermost: bool = False, innermost: bool = False):
        super().__init__()
        self.act = nn.Identity() if outermost else nn.LeakyReLU(0.2, inplace=False)
        use_norm = not (outermost or innermost)
        self.conv = nn.Conv2d(cin, cout, 4, 2, 1, bias=not use_norm)
        self.norm = nn.BatchNorm2d(cout) if use_norm else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.conv(self.act(x)))


class UpBlock(nn.Module):
    """Decoder level: ReLU -> 4x4 transposed conv stride 2 -> BatchNorm -> [SE] -> [dropout].

    The outermost level ends in tanh instead of BatchNorm.
    """

    def __init__(
        self,
        cin: int,
        cout: int,
        outermost: bool = False,
        dropout: float = 0.0,
        se: bool = False,
        tanh: bool = True,
    ) -> None:
        super().__init__()
        self.act = nn.ReLU(inplace=False)
        self.conv = nn.ConvTranspose2d(cin, cout, 4, 2, 1, bias=outermost)
        self.norm: nn.Module = nn.Identity() if outermost else nn.BatchNorm2d(cout)
        self.se: nn.Module = SqueezeExcite(cout) if se else nn.Identity()
        self.noise: nn.Module = NoiseDropout(dropout) if dropout > 0 else nn.Identity()
        self.out: nn.Module = nn.Tanh() if outermost and tanh else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.noise(self.se(self.norm(self.conv(self.act(x))))))


class UNetGenerator(nn.Module):
    """pix2pix U-Net with `depth` levels; skip connections concatenate encoder features.

    Fully convolutional: any H, W that are multiples of 2**depth (`pad_to_multiple`).
    """

    def __init__(
        self,
        in_ch: int,
        out_ch: int,
        ngf: int = 32,
        depth: int = 7,
        max_mult: int = 8,
        dropout: float = 0.2,
        n_dropout: int = 3,
        se: bool = False,
        tanh: bool = True,
    ) -> None:
        super().__init__()
        widths = [ngf * min(2**i, max_mult) for i in range(depth)]  # encoder output widths
        self.depth = depth
        self.down = nn.ModuleList()
        cin = in_ch
        for i, w in enumerate(widths):
            self.down.append(DownBlock(cin, w, outermost=i == 0, innermost=i == depth - 1))
            cin = w
        self.up = nn.ModuleList()
        # up[j] undoes down[depth-1-j]; its input is the previous decoder output + the skip.
        for j in range(depth):
            level = depth - 1 - j
            innermost, outermost = j == 0, level == 0
            cin = widths[level] if innermost else widths[level] * 2
            cout = out_ch if outermost else widths[level - 1]
            self.up.append(
                UpBlock(
                    cin,
                    cout,
                    outermost=outermost,
                    dropout=dropout if 0 < j <= n_dropout and not outermost else 0.0,
                    se=se and not (innermost or outermost),
                    tanh=tanh,
                )
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for block in self.down:
            x = block(x)
            skips.append(x)
        x = skips.pop()
        for j, block in enumerate(self.up):
            if j > 0:
                x = torch.cat([x, skips.pop()], dim=1)
            x = block(x)
        return x


class PatchDiscriminator(nn.Module):
    """The 70x70 PatchGAN (pix2pix `basic`, n_layers=3): one logit per overlapping patch."""

    def __init__(self, in_ch: int, ndf: int = 32, n_layers: int = 3) -> None:
        super().__init__()
        layers: list[nn.Module] = [nn.Conv2d(in_ch, ndf, 4, 2, 1), nn.LeakyReLU(0.2)]
        mult = 1
        for n in range(1, n_layers + 1):
            prev, mult = mult, min(2**n, 8)
            stride = 2 if n < n_layers else 1
            layers += [
                nn.Conv2d(ndf * prev, ndf * mult, 4, stride, 1, bias=False),
                nn.BatchNorm2d(ndf * mult),
                nn.LeakyReLU(0.2),
            ]
        layers.append(nn.Conv2d(ndf * mult, 1, 4, 1, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def init_weights(module: nn.Module, gain: float = 0.02) -> None:
    """pix2pix initialisation: conv weights N(0, 0.02), BatchNorm N(1, 0.02)."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d | nn.ConvTranspose2d | nn.Linear):
            nn.init.normal_(m.weight, 0.0, gain)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.normal_(m.weight, 1.0, gain)
            nn.init.zeros_(m.bias)


# ---- assemblies ---------------------------------------------------------------------------


def _unet(cfg: HatchNetConfig, cin: int, cout: int, se: bool, tanh: bool = True) -> UNetGenerator:
    return UNetGenerator(
        cin, cout, cfg.ngf, cfg.depth, cfg.max_mult, cfg.dropout, cfg.n_dropout, se=se, tanh=tanh
    )


N_TONES = 6  # the six-tone cel shading of §4.4: paper, the four textured tones, ink


class TonalArtMapHead(nn.Module):
    """Renders a sketch from per-pixel tone logits, as the TAM shader of Eq. 4.1 does.

    Tone 0 is paper, tones 1..4 show the input textures nested (tone k carries every stroke
    of tones 1..k: a running minimum of the grey textures), tone 5 is ink. The sketch is
    the tone-probability-weighted mix, with the contour multiplied on top (how the SHAD3S
    sketches draw their lines). The network so predicts *where each tone goes* (smooth,
    light-dependent) and the strokes come from the textures it is given.
    """

    def forward(self, logits: torch.Tensor, cnt: torch.Tensor, tex: torch.Tensor) -> torch.Tensor:
        return self.render(torch.softmax(logits, dim=1), cnt, tex)

    @staticmethod
    def render(p: torch.Tensor, cnt: torch.Tensor, tex: torch.Tensor) -> torch.Tensor:
        """Tone probabilities (B, 6, H, W) -> sketch in [-1, 1]."""
        t = (tex + 1.0) * 0.5  # [0, 1], white paper = 1
        nested = [t[:, 0:1]]
        for k in range(1, t.shape[1]):
            nested.append(torch.minimum(nested[-1], t[:, k : k + 1]))
        tones = torch.cat([torch.ones_like(nested[0]), *nested, torch.zeros_like(nested[0])], 1)
        tam = (p * tones).sum(dim=1, keepdim=True)
        return (tam * (cnt + 1.0) * 0.5) * 2.0 - 1.0


class DirectGenerator(nn.Module):
    """DM: (contour, hint, 4 textures) -> sketch (Eq. 4.3)."""

    in_channels = 6

    def __init__(self, cfg: HatchNetConfig) -> None:
        super().__init__()
        tam = cfg.head == "tam"
        self.g = _unet(cfg, 6, N_TONES if tam else 1, se=False, tanh=not tam)
        self.head: nn.Module | None = TonalArtMapHead() if tam else None

    def forward(self, cnt: torch.Tensor, ill: torch.Tensor, tex: torch.Tensor) -> dict:
        y = self.g(torch.cat([cnt, ill, tex], dim=1))
        if self.head is None:
            return {"sketch": y}
        tones = torch.softmax(y, dim=1)  # also returned: the daemon re-renders them full size
        return {"sketch": self.head.render(tones, cnt, tex), "tones": tones}


class SplitGenerator(nn.Module):
    """SP / SE: (contour, hint) -> 4 masks; (masks, 4 textures) -> sketch (Eq. 4.5).

    The masks are binary, so G1 predicts their logits and training scores them with
    cross-entropy (training/hatch/train.py); tanh(z / 2) = 2·sigmoid(z) - 1 maps them to the
    [-1, 1] grey of every other image. (With L1 on a tanh output, the first CPU run's G1
    settled on "no mask anywhere" within 2,000 iterations: output std 0.001, tanh saturated,
    the gradient gone, and G2 hatched the whole canvas.) In training mode the logits are
    returned too, as "mask_logits".
    """

    in_channels = 6

    def __init__(self, cfg: HatchNetConfig) -> None:
        super().__init__()
        se = cfg.variant == "se"
        tam = cfg.head == "tam"
        self.g1 = _unet(cfg, 2, len(MASKS), se=se, tanh=False)
        self.g2 = _unet(cfg, len(MASKS) + len(TONES), N_TONES if tam else 1, se=se, tanh=not tam)
        self.head: nn.Module | None = TonalArtMapHead() if tam else None

    def forward(self, cnt: torch.Tensor, ill: torch.Tensor, tex: torch.Tensor) -> dict:
        logits = self.g1(torch.cat([cnt, ill], dim=1))
        masks = torch.tanh(0.5 * logits)
        y = self.g2(torch.cat([masks, tex], dim=1))
        out = {"masks": masks, "mask_logits": logits} if self.training else {"masks": masks}
        if self.head is None:
            return {**out, "sketch": y}
        tones = torch.softmax(y, dim=1)
        return {**out, "sketch": self.head.render(tones, cnt, tex), "tones": tones}


def build_generator(cfg: HatchNetConfig) -> DirectGenerator | SplitGenerator:
    gen = DirectGenerator(cfg) if cfg.variant == "dm" else SplitGenerator(cfg)
    init_weights(gen)
    return gen


class Discriminators(nn.Module):
    """The conditional PatchGANs: DM judges (inputs ‖ sketch); SP/SE add (cnt, hint ‖ masks)."""

    def __init__(self, cfg: HatchNetConfig) -> None:
        super().__init__()
        if cfg.variant == "dm":
            self.d = nn.ModuleDict({"sketch": PatchDiscriminator(7, cfg.ndf, cfg.d_layers)})
        else:
            self.d = nn.ModuleDict(
                {
                    "masks": PatchDiscriminator(2 + len(MASKS), cfg.ndf, cfg.d_layers),
                    "sketch": PatchDiscriminator(
                        len(MASKS) + len(TONES) + 1, cfg.ndf, cfg.d_layers
                    ),
                }
            )
        init_weights(self)

    def conditions(self, key: str, batch: dict[str, torch.Tensor], out: dict) -> torch.Tensor:
        """The condition a discriminator sees beside its image (what its generator saw)."""
        if key == "masks":
            return torch.cat([batch["cnt"], batch["ill"]], dim=1)
        if "masks" in out:  # SP/SE: G2's input is the predicted masks + textures
            return torch.cat([out["masks"].detach(), batch["tex"]], dim=1)
        return torch.cat([batch["cnt"], batch["ill"], batch["tex"]], dim=1)

    def forward(self, key: str, cond: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        return self.d[key](torch.cat([cond, image], dim=1))


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def pad_to_multiple(
    x: torch.Tensor, multiple: int, value: float = 1.0
) -> tuple[torch.Tensor, tuple]:
    """Pad H, W up to a multiple with `value` (white paper); return the crop to undo it."""
    h, w = x.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph == 0 and pw == 0:
        return x, (0, h, 0, w)
    top, left = ph // 2, pw // 2
    x = F.pad(x, (left, pw - left, top, ph - top), value=value)
    return x, (top, top + h, left, left + w)
