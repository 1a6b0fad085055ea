"""The vertex/edge/background segmentation U-Net of thesis §3.3.1 (Fig. 3.2).

A net is named by the 4-tuple (k1 k2 d r): k1 is the first convolution's
kernel, k2 the kernel of every later convolution, d the number of
downsamplings (= upsamplings) and r the convolutions per level. Downsampling
is a strided convolution and upsampling a strided transposed convolution;
skip connections join encoder and decoder at each level.

Two layouts share the blocks:
- `padded=True`: 'same'-padded convolutions, output size = input size for any
  input whose sides are multiples of 2**d (the Segmenter pads to that).
- `padded=False`: the seed's valid-convolution *mirror* design. Every valid
  convolution of the encoder is mirrored by a valid transposed convolution of
  the same kernel in the decoder, so sizes grow back exactly, skips need no
  cropping and the output is the input's size. Only some input sizes work out
  (each level must be even before a downsampling): `valid_size` finds the next one.
The vanilla U-Net of Table 3.1 is (3 3 4 2) with padding.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

CLASSES = ("background", "edge", "vertex")


class NetConfigError(ValueError):
    """A (k1 k2 d r) that cannot work, or for an input size it cannot take."""


@dataclass(frozen=True)
class NetSpec:
    k1: int = 7
    k2: int = 3
    d: int = 4
    r: int = 3
    width: int = 8  # channels at full resolution; doubles per level up to max_width
    max_width: int = 64
    padded: bool = True

    @property
    def name(self) -> str:
        layout = "" if self.padded else " valid"
        return f"Net ({self.k1} {self.k2} {self.d} {self.r}){layout} w{self.width}"

    def as_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> NetSpec:
        known = {k: data[k] for k in cls.__dataclass_fields__ if k in data}
        try:
            spec = cls(**known)
        except TypeError as exc:
            raise NetConfigError(f"bad network description {data}: {exc}") from None
        spec.check()
        return spec

    def check(self) -> None:
        for field_name in ("k1", "k2", "d", "r", "width", "max_width"):
            value = getattr(self, field_name)
            if not isinstance(value, int) or isinstance(value, bool):
                raise NetConfigError(f"net.{field_name} must be an integer, not {value!r}")
        if self.k1 < 1 or self.k2 < 1:
            raise NetConfigError(f"kernels must be >= 1 (got k1={self.k1}, k2={self.k2})")
        if self.padded and (self.k1 % 2 == 0 or self.k2 % 2 == 0):
            raise NetConfigError(
                f"a padded net needs odd kernels to keep its size (got k1={self.k1}, k2={self.k2})"
            )
        if not 0 <= self.d <= 8:
            raise NetConfigError(f"depth d={self.d} is outside 0..8")
        if not 1 <= self.r <= 8:
            raise NetConfigError(f"convolutions per level r={self.r} is outside 1..8")
        if self.width < 1 or self.max_width < self.width:
            raise NetConfigError(
                f"width {self.width} must be >= 1 and <= max_width {self.max_width}"
            )

    @property
    def stride(self) -> int:
        """The net's total downsampling: it maps an image shifted by a multiple of this to the
        same output shifted, and any other shift to slightly different numbers."""
        return 2**self.d

    def channels(self, level: int) -> int:
        return min(self.width * 2**level, self.max_width)

    def sizes(self, n: int) -> list[int] | None:
        """Feature sizes after each encoder level for input side n, or None if n cannot work."""
        if self.padded:
            if n % (2**self.d) or n < 2**self.d:
                return None
            return [n // 2**level for level in range(self.d + 1)]
        out = []
        a = n - (self.k1 - 1) - (self.r - 1) * (self.k2 - 1)
        for level in range(self.d + 1):
            if level:
                if a % 2:
                    return None
                a = a // 2 - self.r * (self.k2 - 1)
                if level == self.d:
                    # The bottom block's r convolutions are mirrored inside the bottom.
                    a -= self.r * (self.k2 - 1)
            if a < 1:
                return None
            out.append(a)
        return out

    def valid_size(self, n: int, limit: int = 1 << 15) -> int:
        """The smallest side >= n that this net accepts."""
        for m in range(max(n, 1), limit):
            if self.sizes(m) is not None:
                return m
        raise NetConfigError(f"{self.name} accepts no input size between {n} and {limit}")

    def require(self, n: int) -> None:
        if self.sizes(n) is None:
            try:
                nxt: int | None = self.valid_size(n)
            except NetConfigError:
                nxt = None
            hint = f"; the nearest size it takes is {nxt}" if nxt else ""
            raise NetConfigError(f"{self.name} cannot take a {n}-px input{hint}")


def _conv(cin: int, cout: int, k: int, padded: bool, transposed: bool = False) -> nn.Sequential:
    if transposed:
        layer: nn.Module = nn.ConvTranspose2d(cin, cout, k, bias=False)
    else:
        layer = nn.Conv2d(cin, cout, k, padding=k // 2 if padded else 0, bias=False)
    return nn.Sequential(layer, nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class SegUNet(nn.Module):
    """Maps (B,1,H,W) grey images in [0,1] (ink dark) to (B,3,H,W) class logits."""

    def __init__(self, spec: NetSpec) -> None:
        super().__init__()
        spec.check()
        self.spec = spec
        p, k1, k2, d, r = spec.padded, spec.k1, spec.k2, spec.d, spec.r
        ch = [spec.channels(level) for level in range(d + 1)]
        self.enc = nn.ModuleList()
        self.down = nn.ModuleList()
        self.up = nn.ModuleList()
        self.dec = nn.ModuleList()
        # Encoder: level 0 opens with the k1 kernel; deeper levels open with a downsampling.
        self.enc.append(
            nn.Sequential(
                _conv(1, ch[0], k1, p), *[_conv(ch[0], ch[0], k2, p) for _ in range(r - 1)]
            )
        )
        for level in range(1, d + 1):
            self.down.append(
                nn.Sequential(
                    nn.Conv2d(ch[level - 1], ch[level], 2, stride=2, bias=False),
                    nn.BatchNorm2d(ch[level]),
                    nn.ReLU(inplace=True),
                )
            )
            self.enc.append(nn.Sequential(*[_conv(ch[level], ch[level], k2, p) for _ in range(r)]))
        # Bottom: in the mirror design its convolutions are undone by transposed ones.
        self.bottom = (
            nn.Identity()
            if p or d == 0
            else nn.Sequential(*[_conv(ch[d], ch[d], k2, p, transposed=True) for _ in range(r)])
        )
        # Decoder, from the deepest level up: upsample, join the skip, r convolutions.
        for level in range(d - 1, -1, -1):
            self.up.append(
                nn.Sequential(
                    nn.ConvTranspose2d(ch[level + 1], ch[level], 2, stride=2, bias=False),
                    nn.BatchNorm2d(ch[level]),
                    nn.ReLU(inplace=True),
                )
            )
            self.dec.append(self._decoder_level(level, ch))
        self.head = nn.Conv2d(ch[0], len(CLASSES), 1)

    def _decoder_level(self, level: int, ch: list[int]) -> nn.Sequential:
        s, c = self.spec, ch[level]
        if s.padded:
            return nn.Sequential(
                _conv(2 * c, c, s.k2, True), *[_conv(c, c, s.k2, True) for _ in range(s.r - 1)]
            )
        # Mirror of the encoder level, in reverse: level 0 ends with the k1 transposed conv.
        kernels = [s.k2] * s.r if level else [s.k2] * (s.r - 1) + [s.k1]
        layers = [_conv(2 * c, c, kernels[0], False, transposed=True)]
        layers += [_conv(c, c, k, False, transposed=True) for k in kernels[1:]]
        return nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for level, block in enumerate(self.enc):
            if level:
                x = self.down[level - 1](x)
            x = block(x)
            skips.append(x)
        x = self.bottom(skips.pop())
        for up, dec in zip(self.up, self.dec, strict=True):
            x = up(x)
            x = dec(torch.cat([x, skips.pop()], dim=1))
        return self.head(x)


def vanilla_spec(width: int = 8, d: int = 4) -> NetSpec:
    """The vanilla U-Net of Table 3.1 in our nomenclature: (3 3 4 2), padded."""
    return NetSpec(k1=3, k2=3, d=d, r=2, width=width, padded=True)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def image_to_tensor(gray: torch.Tensor) -> torch.Tensor:
    """Grey uint8 (dark ink on white) -> net input in [0,1] with ink = 1 and paper = 0.

    Ink-positive input means zero padding reads as blank paper.
    """
    return 1.0 - gray.float() / 255.0


@torch.no_grad()
def fuse_batchnorm(model: SegUNet) -> SegUNet:
    """Fold each BatchNorm into the convolution before it (inference only; same outputs)."""
    for module in model.modules():
        if not isinstance(module, nn.Sequential):
            continue
        layers = list(module)
        for i in range(len(layers) - 1):
            conv, bn = layers[i], layers[i + 1]
            if not isinstance(bn, nn.BatchNorm2d) or not isinstance(
                conv, nn.Conv2d | nn.ConvTranspose2d
            ):
                continue
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            shape = [1] * conv.weight.dim()
            out_dim = 1 if isinstance(conv, nn.ConvTranspose2d) else 0
            shape[out_dim] = -1
            conv.weight.mul_(scale.reshape(shape))
            bias = bn.bias - bn.running_mean * scale
            if conv.bias is not None:
                bias = bias + conv.bias * scale
            conv.bias = nn.Parameter(bias)
            module[i + 1] = nn.Identity()
    return model
