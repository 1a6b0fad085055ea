"""The solid grammar's statistics and encoding, outside Blender (thesis §4.4.1-4.4.2)."""

from __future__ import annotations

import math
import random
from collections import Counter

import pytest

from blender_scripts.grammar import (
    DEFAULT_ORIENTATION_PMF,
    DEFAULT_PRIMITIVE_PMF,
    DIFFERENCE,
    ORIENTATIONS,
    PRIMITIVES,
    SCALE_BOUNDS,
    SEED_LISTED_PMF,
    TRANSLATION_BOUNDS,
    UNION,
    Composite,
    GrammarConfig,
    GrammarError,
    decode,
    encode,
    leaf_indices,
    operators,
    parse_pmf,
    sample_composite,
    sample_counts,
)


def test_hatchdata_default_pmf_is_documented_completion() -> None:
    assert math.isclose(sum(DEFAULT_PRIMITIVE_PMF), 1.0)
    assert math.isclose(sum(SEED_LISTED_PMF), 24 / 35)
    expected = [v / 25 for v in (10, 10, 2, 1, 1, 1)]
    assert all(math.isclose(a, b) for a, b in zip(DEFAULT_PRIMITIVE_PMF, expected, strict=True))
    # The seed's ratios are kept.
    assert math.isclose(DEFAULT_PRIMITIVE_PMF[0] / DEFAULT_PRIMITIVE_PMF[2], (2 / 7) / (2 / 35))
    assert math.isclose(sum(DEFAULT_ORIENTATION_PMF), 1.0)


@pytest.mark.parametrize("f", [0.2, 0.5, 0.9])
@pytest.mark.parametrize("k", [2, 4, 6])
def test_hatchdata_pair_count_expectation(f: float, k: int) -> None:
    rng = random.Random(7)
    cfg = GrammarConfig(max_solids=k, symmetry_rate=f)
    trials = 6000
    by_n: dict[int, list[int]] = {}
    for _ in range(trials):
        n, n1, n2 = sample_counts(rng, cfg)
        assert n1 + 2 * n2 == n and 1 <= n <= k
        by_n.setdefault(n, []).append(n2)
    for n, n2s in by_n.items():
        mean = sum(n2s) / len(n2s)
        expect = (n // 2) * f  # = 0.5·N·f for even N
        if n % 2 == 0:
            assert math.isclose(expect, 0.5 * n * f)
        sd = math.sqrt(max((n // 2) * f * (1 - f), 1e-9) / len(n2s))
        assert abs(mean - expect) < 5 * sd + 1e-9, (n, mean, expect)
    counts = Counter(len(v) for v in by_n.values())
    assert sorted(by_n) == list(range(1, k + 1))  # N uniform on 1..K: every value appears
    assert counts


def test_hatchdata_operator_frequency() -> None:
    rng = random.Random(3)
    cfg = GrammarConfig(max_solids=6, symmetry_rate=0.0, union_rate=0.7)
    ops: list[str] = []
    for _ in range(4000):
        ops += operators(sample_composite(rng, cfg).tree)
    share = ops.count(UNION) / len(ops)
    sd = math.sqrt(0.7 * 0.3 / len(ops))
    assert abs(share - 0.7) < 5 * sd
    assert set(ops) == {UNION, DIFFERENCE}


def test_hatchdata_primitive_and_orientation_frequencies() -> None:
    rng = random.Random(11)
    cfg = GrammarConfig(max_solids=1)
    kinds: Counter = Counter()
    orients: Counter = Counter()
    trials = 20000
    for _ in range(trials):
        p = sample_composite(rng, cfg).primitives[0]
        kinds[p.kind] += 1
        orients[p.orientation] += 1
    for names, pmf, counter in (
        (PRIMITIVES, DEFAULT_PRIMITIVE_PMF, kinds),
        (ORIENTATIONS, DEFAULT_ORIENTATION_PMF, orients),
    ):
        for name, prob in zip(names, pmf, strict=True):
            sd = math.sqrt(prob * (1 - prob) / trials)
            assert abs(counter[name] / trials - prob) < 5 * sd, (name, counter[name] / trials, prob)


def test_hatchdata_transforms_within_bounds_and_pairs_mirrored() -> None:
    rng = random.Random(5)
    cfg = GrammarConfig(max_solids=6, symmetry_rate=1.0)
    seen_pair = False
    for _ in range(300):
        comp = sample_composite(rng, cfg)
        assert sorted(leaf_indices(comp.tree)) == list(range(comp.n_leaves))
        for p in comp.primitives:
            assert all(SCALE_BOUNDS[0][i] <= p.scale[i] <= SCALE_BOUNDS[1][i] for i in range(3))
            if p.symmetric_with is None:
                assert all(
                    TRANSLATION_BOUNDS[0][i] <= p.translation[i] <= TRANSLATION_BOUNDS[1][i]
                    for i in range(3)
                )
        for p in comp.primitives:
            if p.mirror_axis is None:
                continue
            seen_pair = True
            q = comp.primitives[p.symmetric_with]
            k = "XYZ".index(p.mirror_axis)
            assert p.mirror_axis in ("X", "Y") and q.kind == p.kind and q.scale == p.scale
            # t_A <- t_A ± r: both copies sit symmetrically about the sampled centre.
            assert math.isclose(
                p.translation[k] + q.translation[k], 2 * p.mirror_centre, abs_tol=1e-9
            )
            assert f"{UNION} {q.index} {p.index}" in comp.prefix  # the pair is a unit subtree
    assert seen_pair


@pytest.mark.parametrize(
    "text",
    ["∪ 5 − ∪ ∪ 2 3 ∪ 4 0 1", "∪ ∪ 2 3 − ∪ 0 1 ∪ 4 5", "∪ 0 1", "∪ ∪ 1 2 0", "∪ ∪ 2 3 − 0 1"],
)
def test_hatchdata_thesis_examples_round_trip(text: str) -> None:
    assert encode(decode(text)) == text


def test_hatchdata_ascii_aliases_and_bad_trees() -> None:
    assert encode(decode("U 0 - 1 2")) == "∪ 0 − 1 2"
    for bad, what in (
        ("", "empty"),
        ("∪ 0", "ends early"),
        ("∪ 0 1 2", "extra"),
        ("∪ 0 x", "neither"),
        ("∪ 0 2", "0..N-1"),
    ):
        with pytest.raises(GrammarError, match=what):
            decode(bad)


def test_hatchdata_composite_json_round_trip() -> None:
    comp = sample_composite(random.Random(1), GrammarConfig(max_solids=6))
    again = Composite.from_json(comp.to_json())
    assert again.prefix == comp.prefix and again.primitives == comp.primitives


def test_hatchdata_invalid_pmfs_are_named() -> None:
    with pytest.raises(GrammarError, match="needs 6 values"):
        parse_pmf("0.5,0.5", PRIMITIVES, "primitive")
    with pytest.raises(GrammarError, match="sums to"):
        parse_pmf("0.2,0.2,0.2,0.2,0.2,0.2", PRIMITIVES, "primitive")
    with pytest.raises(GrammarError, match="negative"):
        parse_pmf("1.2,-0.2,0,0,0,0", PRIMITIVES, "primitive")
    with pytest.raises(GrammarError, match="not a number"):
        parse_pmf("a,b,c,d,e,f", PRIMITIVES, "primitive")
    with pytest.raises(GrammarError, match="unknown primitive"):
        parse_pmf("cube=1,torus=0", PRIMITIVES, "primitive")
    assert parse_pmf("2/7,2/7,2/35,1/35,1/35,11/35", PRIMITIVES, "primitive")[5] == pytest.approx(
        11 / 35
    )
    named = parse_pmf(
        "cube=0.5,cylinder=0.5,prism=0,sphere=0,pyramid=0,cone=0", PRIMITIVES, "primitive"
    )
    assert named[:2] == (0.5, 0.5)


@pytest.mark.parametrize("k", [0, 7, -1])
def test_hatchdata_subset_bound_checked(k: int) -> None:
    with pytest.raises(GrammarError, match="1..6"):
        GrammarConfig(max_solids=k)
