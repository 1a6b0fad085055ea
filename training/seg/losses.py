"""Training objectives of §3.3.1: XENT, class-balanced XENT (Eq. 3.2) and MWX (Eq. 3.3).

All three are Eq. 3.1, L = -sum_x w(x) log p_l(x)(x), averaged over pixels:
- xent: w(x) = 1;
- balanced: w(x) = omega(l(x)), omega(l) = (1/p_c(l)) / sum_l' (1/p_c(l')), with p_c the
  class frequencies (Eq. 3.2);
- mwx: w(x) = max(omega(l(x)), omega(rho(x))), rho(x) the predicted label (Eq. 3.3), so a
  pixel predicted as a rare class costs as much as a pixel that truly is one.
The weights carry no gradient: they choose how much each pixel's error counts.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

LOSSES = ("xent", "balanced", "mwx")


def class_weights(frequencies: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Eq. 3.2: inverse class frequencies, normalised to sum to one."""
    inv = 1.0 / frequencies.clamp_min(eps)
    return inv / inv.sum()


def label_frequencies(labels: torch.Tensor, classes: int = 3) -> torch.Tensor:
    counts = torch.bincount(labels.reshape(-1).long(), minlength=classes).double()
    return (counts / counts.sum().clamp_min(1)).float()


def pixel_weights(
    kind: str, logits: torch.Tensor, labels: torch.Tensor, omega: torch.Tensor | None
) -> torch.Tensor | None:
    if kind == "xent":
        return None
    if omega is None:
        raise ValueError(f"the {kind} loss needs class weights (omega)")
    omega = omega.to(logits.device, logits.dtype)
    true_w = omega[labels]
    if kind == "balanced":
        return true_w
    if kind == "mwx":
        pred = logits.detach().argmax(dim=1)
        return torch.maximum(true_w, omega[pred])
    raise ValueError(f"unknown loss {kind!r}: use one of {', '.join(LOSSES)}")


def seg_loss(
    kind: str, logits: torch.Tensor, labels: torch.Tensor, omega: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean over pixels of -w(x) log p_l(x)(x); logits (B,K,H,W), labels (B,H,W) int64."""
    nll = F.cross_entropy(logits, labels.long(), reduction="none")
    w = pixel_weights(kind, logits, labels.long(), omega)
    return nll.mean() if w is None else (w * nll).mean()
