"""XENT, class-balanced XENT (Eq. 3.2) and MWX (Eq. 3.3) against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from training.seg.losses import class_weights, label_frequencies, seg_loss

# Two pixels, three classes. Pixel 0 is truly background and predicted background;
# pixel 1 is truly an edge but predicted vertex.
LOGITS = torch.tensor([[2.0, 0.0, 0.0], [0.0, 1.0, 3.0]]).T.reshape(1, 3, 1, 2)
LABELS = torch.tensor([[[0, 1]]])


def logp(row: list[float], k: int) -> float:
    return row[k] - math.log(sum(math.exp(v) for v in row))


NLL0 = -logp([2.0, 0.0, 0.0], 0)  # = log(1 + 2 e^-2)
NLL1 = -logp([0.0, 1.0, 3.0], 1)


def test_class_weights_are_normalised_inverse_frequencies() -> None:
    freq = torch.tensor([0.5, 0.25, 0.25])
    # 1/p = (2, 4, 4), normalised by 10.
    assert torch.allclose(class_weights(freq), torch.tensor([0.2, 0.4, 0.4]))
    assert torch.allclose(label_frequencies(torch.tensor([0, 0, 1, 2])), freq)


def test_xent() -> None:
    assert seg_loss("xent", LOGITS, LABELS).item() == pytest.approx((NLL0 + NLL1) / 2, rel=1e-6)


def test_balanced_weights_by_true_label() -> None:
    omega = torch.tensor([0.1, 0.3, 0.6])
    want = (0.1 * NLL0 + 0.3 * NLL1) / 2
    assert seg_loss("balanced", LOGITS, LABELS, omega).item() == pytest.approx(want, rel=1e-6)


def test_mwx_takes_the_max_of_true_and_predicted_weight() -> None:
    omega = torch.tensor([0.1, 0.3, 0.6])
    # Pixel 0: true bg, predicted bg -> 0.1. Pixel 1: true edge (0.3), predicted vertex (0.6) -> 0.6.
    want = (0.1 * NLL0 + 0.6 * NLL1) / 2
    assert seg_loss("mwx", LOGITS, LABELS, omega).item() == pytest.approx(want, rel=1e-6)


def test_weights_carry_no_gradient_and_bad_kinds_fail() -> None:
    logits = LOGITS.clone().requires_grad_(True)
    seg_loss("mwx", logits, LABELS, torch.tensor([0.1, 0.3, 0.6])).backward()
    assert torch.isfinite(logits.grad).all()
    with pytest.raises(ValueError, match="unknown loss"):
        seg_loss("dice", LOGITS, LABELS, torch.tensor([0.1, 0.3, 0.6]))
    with pytest.raises(ValueError, match="needs class weights"):
        seg_loss("mwx", LOGITS, LABELS)
