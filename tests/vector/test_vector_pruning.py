"""Candidate pruning gives the same graph as the seed's all-pairs inference."""

from __future__ import annotations

import pytest

from daemon.vector.graph import VectorParams, masks_from_labels, vectorise_masks

sample_mod = pytest.importorskip("training.lines.sample")


@pytest.mark.parametrize("source", sample_mod.SOURCES)
@pytest.mark.parametrize("pen", [2.0, 6.0])
def test_vector_pruned_equals_naive_on_test_samples(source: str, pen: float):
    for index in range(1):
        s = sample_mod.make_sample(source, "test", index, size=256, pen_width=pen)
        probs = masks_from_labels(s.labels)
        pruned = vectorise_masks(s.image, probs, VectorParams(naive=False))
        naive = vectorise_masks(s.image, probs, VectorParams(naive=True))
        assert pruned.edges == naive.edges
        assert pruned.history == naive.history
        assert pruned.candidates < naive.candidates or naive.candidates <= 3
