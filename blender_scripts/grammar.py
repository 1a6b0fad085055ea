"""The solid grammar of SHAD3S (thesis §4.4.1) and its transformed primitives (§4.4.2).

    <Geometry>           |= <Op> <Geometry> <Geometry> | <TransformedPrimitive>
    <Op>                 |= ∪ | −
    <TransformedPrimitive> |= a transformed primitive | a transformed symmetric pair

Sampling a composite:
* the number of leaves N is uniform on 1..K (K = the subset's solid bound);
* symmetric pairs come from a Bernoulli process with rate f: N2 ~ Binomial(⌊N/2⌋, f), so
  E[N2] = 0.5·N·f for even N (a pair needs two leaves, so 0.5·(N−1)·f for odd N) and N1 = N − 2·N2;
* the N1 singles and N2 pairs (a pair is the unit subtree `∪ i i+1`) are combined bottom up:
  two units drawn at random become `Op A B`, with Op = ∪ with probability p_union, else −.

Trees are written in prefix notation, e.g. `∪ 5 − ∪ ∪ 2 3 ∪ 4 0 1`.

Pure Python (no bpy, no numpy): Blender's interpreter imports it, and it is unit-tested outside
Blender.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

PRIMITIVES: tuple[str, ...] = ("cube", "cylinder", "prism", "sphere", "pyramid", "cone")

# The seed (§4.4.2) lists only five masses for six primitives, summing to 24/35:
SEED_LISTED_PMF: tuple[float, ...] = (2 / 7, 2 / 7, 2 / 35, 1 / 35, 1 / 35)
# Our completion: the missing sixth value (cone) takes the same mass as its closest sibling,
# the pyramid (both are apex solids), and the six are renormalised: (10, 10, 2, 1, 1, 1) / 25.
# The ratios the seed gives are kept exactly.
DEFAULT_PRIMITIVE_PMF: tuple[float, ...] = tuple(
    v / sum((*SEED_LISTED_PMF, 1 / 35)) for v in (*SEED_LISTED_PMF, 1 / 35)
)

ORIENTATIONS: tuple[str, ...] = ("+X", "+Y", "+Z", "-X", "-Y", "-Z")
DEFAULT_ORIENTATION_PMF: tuple[float, ...] = (1 / 16, 1 / 16, 1 / 2, 1 / 16, 1 / 16, 1 / 4)

SCALE_BOUNDS = ((0.2, 0.2, 0.2), (1.1, 1.1, 1.1))
TRANSLATION_BOUNDS = ((-0.7, -0.7, 0.0), (0.7, 0.7, 0.3))
SYMMETRY_AXES = ("X", "Y")
# r ~ N(0.4, 0.25) read as N(mean, variance), the usual notation: sigma = 0.5.
SYMMETRY_SHIFT_MEAN = 0.4
SYMMETRY_SHIFT_STD = math.sqrt(0.25)

UNION = "∪"
DIFFERENCE = "−"
# ASCII spellings accepted when decoding (the shell and some editors mangle ∪ and −).
_OP_ALIASES = {
    UNION: UNION,
    "U": UNION,
    "u": UNION,
    "|": UNION,
    DIFFERENCE: DIFFERENCE,
    "-": DIFFERENCE,
}

MAX_SOLIDS = 6
Tree = int | tuple[str, "Tree", "Tree"]


class GrammarError(ValueError):
    """A bad grammar parameter or tree string; the message says what to change."""


def check_pmf(values: Sequence[float], names: Sequence[str], what: str) -> tuple[float, ...]:
    """Validate a probability mass function over `names`; GrammarError says what is wrong."""
    vals = list(values)
    if len(vals) != len(names):
        raise GrammarError(
            f"the {what} PMF needs {len(names)} values, one for each of {', '.join(names)}; "
            f"got {len(vals)}"
        )
    for name, v in zip(names, vals, strict=True):
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise GrammarError(
                f"the {what} PMF value for {name} must be a finite number, got {v!r}"
            )
        if v < 0:
            raise GrammarError(
                f"the {what} PMF value for {name} is negative ({v}); use values >= 0"
            )
    total = math.fsum(vals)
    if abs(total - 1.0) > 1e-6:
        raise GrammarError(
            f"the {what} PMF sums to {total:.6g}, not 1; rescale it "
            f"(e.g. divide every value by {total:.6g})"
        )
    return tuple(float(v) for v in vals)


def parse_pmf(text: str, names: Sequence[str], what: str) -> tuple[float, ...]:
    """Parse "a,b,c,..." (fractions like 2/7 allowed) or "name=value,..." into a checked PMF."""
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if not parts:
        raise GrammarError(f"the {what} PMF is empty; give {len(names)} comma-separated values")

    def num(s: str) -> float:
        try:
            if "/" in s:
                a, b = s.split("/", 1)
                return float(a) / float(b)
            return float(s)
        except (ValueError, ZeroDivisionError):
            raise GrammarError(f"the {what} PMF value {s!r} is not a number or fraction") from None

    if all("=" in p for p in parts):
        table: dict[str, float] = {}
        for p in parts:
            key, val = (s.strip() for s in p.split("=", 1))
            if key not in names:
                raise GrammarError(f"unknown {what} {key!r} in the PMF; known: {', '.join(names)}")
            table[key] = num(val)
        missing = [n for n in names if n not in table]
        if missing:
            raise GrammarError(f"the {what} PMF lacks a value for {', '.join(missing)}")
        return check_pmf([table[n] for n in names], names, what)
    if any("=" in p for p in parts):
        raise GrammarError(f"the {what} PMF mixes name=value and plain values; use one style")
    return check_pmf([num(p) for p in parts], names, what)


@dataclass(frozen=True)
class GrammarConfig:
    max_solids: int = 1
    symmetry_rate: float = 0.5  # f, the Bernoulli rate of symmetric pairs
    union_rate: float = 0.7  # probability that a combining node is ∪ rather than −
    primitive_pmf: tuple[float, ...] = DEFAULT_PRIMITIVE_PMF
    orientation_pmf: tuple[float, ...] = DEFAULT_ORIENTATION_PMF
    exact_leaves: int | None = None  # fix N instead of N ~ U{1..K} (benchmarks per solid count)

    def __post_init__(self) -> None:
        if self.exact_leaves is not None and not 1 <= self.exact_leaves <= self.max_solids:
            raise GrammarError(
                f"exact_leaves must be in 1..K={self.max_solids}, got {self.exact_leaves}"
            )
        if isinstance(self.max_solids, bool) or not isinstance(self.max_solids, int):
            raise GrammarError(
                f"the solid bound K must be an integer 1..6, got {self.max_solids!r}"
            )
        if not 1 <= self.max_solids <= MAX_SOLIDS:
            raise GrammarError(
                f"the solid bound K (the subset) must be in 1..{MAX_SOLIDS}, got {self.max_solids}"
            )
        for name, rate in (
            ("symmetry rate f", self.symmetry_rate),
            ("union rate", self.union_rate),
        ):
            if not (isinstance(rate, int | float) and 0.0 <= rate <= 1.0):
                raise GrammarError(f"the {name} must be a probability in [0, 1], got {rate!r}")
        check_pmf(self.primitive_pmf, PRIMITIVES, "primitive")
        check_pmf(self.orientation_pmf, ORIENTATIONS, "orientation")


@dataclass
class Primitive:
    """One transformed primitive: world = t + M·R·S·local, local solid inside [-0.5, 0.5]³.

    R turns the solid's own +Z axis (a cone's apex, a cylinder's axis) to `orientation`;
    M mirrors the world axis `mirror_axis` about the plane through the pair's centre when this
    primitive is the mirrored clone of `symmetric_with`.
    """

    index: int
    kind: str
    orientation: str
    scale: tuple[float, float, float]
    translation: tuple[float, float, float]
    symmetric_with: int | None = None
    mirror_axis: str | None = None
    mirror_centre: float | None = None

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["scale"], d["translation"] = (
            list(self.scale),
            list(self.translation),
        )  # as JSON reads back
        return d

    @staticmethod
    def from_json(d: dict[str, Any]) -> Primitive:
        return Primitive(
            index=int(d["index"]),
            kind=str(d["kind"]),
            orientation=str(d["orientation"]),
            scale=tuple(float(v) for v in d["scale"]),  # type: ignore[arg-type]
            translation=tuple(float(v) for v in d["translation"]),  # type: ignore[arg-type]
            symmetric_with=d.get("symmetric_with"),
            mirror_axis=d.get("mirror_axis"),
            mirror_centre=d.get("mirror_centre"),
        )


@dataclass
class Composite:
    tree: Tree
    primitives: list[Primitive]
    n_single: int
    n_pairs: int
    prefix: str = field(default="")

    @property
    def n_leaves(self) -> int:
        return self.n_single + 2 * self.n_pairs

    def to_json(self) -> dict[str, Any]:
        return {
            "prefix": self.prefix or encode(self.tree),
            "n_leaves": self.n_leaves,
            "n_single": self.n_single,
            "n_pairs": self.n_pairs,
            "primitives": [p.to_json() for p in self.primitives],
        }

    @staticmethod
    def from_json(d: dict[str, Any]) -> Composite:
        tree = decode(d["prefix"])
        return Composite(
            tree=tree,
            primitives=[Primitive.from_json(p) for p in d["primitives"]],
            n_single=int(d["n_single"]),
            n_pairs=int(d["n_pairs"]),
            prefix=encode(tree),
        )


def _choice(rng: random.Random, names: Sequence[str], pmf: Sequence[float]) -> str:
    return rng.choices(list(names), weights=list(pmf), k=1)[0]


def sample_counts(rng: random.Random, cfg: GrammarConfig) -> tuple[int, int, int]:
    """(N, N1, N2): N uniform on 1..K, N2 ~ Binomial(⌊N/2⌋, f), N1 = N − 2·N2."""
    n = cfg.exact_leaves or rng.randint(1, cfg.max_solids)
    n2 = sum(1 for _ in range(n // 2) if rng.random() < cfg.symmetry_rate)
    return n, n - 2 * n2, n2


def sample_tree(
    rng: random.Random, n_single: int, n_pairs: int, union_rate: float
) -> tuple[Tree, list[tuple[int, int]]]:
    """The bottom-up tree over N1 singles and N2 pairs; also returns the pairs' leaf indices."""
    kinds = ["single"] * n_single + ["pair"] * n_pairs
    rng.shuffle(kinds)
    units: list[Tree] = []
    pairs: list[tuple[int, int]] = []
    index = 0
    for kind in kinds:
        if kind == "pair":
            units.append((UNION, index, index + 1))
            pairs.append((index, index + 1))
            index += 2
        else:
            units.append(index)
            index += 1
    while len(units) > 1:
        a, b = rng.sample(range(len(units)), 2)
        op = UNION if rng.random() < union_rate else DIFFERENCE
        node: Tree = (op, units[a], units[b])
        units = [u for k, u in enumerate(units) if k not in (a, b)] + [node]
    return units[0], pairs


def _sample_transform(rng: random.Random) -> tuple[tuple[float, ...], tuple[float, ...]]:
    lo, hi = SCALE_BOUNDS
    scale = tuple(rng.uniform(lo[i], hi[i]) for i in range(3))
    lo, hi = TRANSLATION_BOUNDS
    translation = tuple(rng.uniform(lo[i], hi[i]) for i in range(3))
    return scale, translation


def sample_composite(rng: random.Random, cfg: GrammarConfig) -> Composite:
    """One random composite: counts, tree and transformed primitives (§4.4.1-4.4.2)."""
    _, n1, n2 = sample_counts(rng, cfg)
    tree, pairs = sample_tree(rng, n1, n2, cfg.union_rate)
    paired = {i: j for i, j in pairs}
    clones = {j for _, j in pairs}
    prims: dict[int, Primitive] = {}
    for index in range(n1 + 2 * n2):
        if index in clones:
            continue
        kind = _choice(rng, PRIMITIVES, cfg.primitive_pmf)
        orientation = _choice(rng, ORIENTATIONS, cfg.orientation_pmf)
        scale, t = _sample_transform(rng)
        if index not in paired:
            prims[index] = Primitive(index, kind, orientation, scale, t)  # type: ignore[arg-type]
            continue
        # A symmetric pair: t_A <- t_A ± r, the second one mirrored about the old t_A.
        axis = rng.choice(SYMMETRY_AXES)
        k = "XYZ".index(axis)
        r = rng.gauss(SYMMETRY_SHIFT_MEAN, SYMMETRY_SHIFT_STD)
        centre = t[k]
        ta, tb = list(t), list(t)
        ta[k], tb[k] = centre + r, centre - r
        j = paired[index]
        prims[index] = Primitive(index, kind, orientation, scale, tuple(ta), j, None, centre)  # type: ignore[arg-type]
        prims[j] = Primitive(j, kind, orientation, scale, tuple(tb), index, axis, centre)  # type: ignore[arg-type]
    ordered = [prims[i] for i in range(n1 + 2 * n2)]
    return Composite(tree, ordered, n1, n2, encode(tree))


def encode(tree: Tree) -> str:
    """Prefix notation: `∪ 5 − ∪ ∪ 2 3 ∪ 4 0 1`."""
    out: list[str] = []

    def walk(t: Tree) -> None:
        if isinstance(t, int):
            out.append(str(t))
            return
        out.append(t[0])
        walk(t[1])
        walk(t[2])

    walk(tree)
    return " ".join(out)


def decode(text: str) -> Tree:
    """Parse a prefix tree (∪/U/| and −/- accepted); GrammarError says where it is malformed."""
    tokens = text.split()
    if not tokens:
        raise GrammarError("the CSG tree string is empty")
    pos = 0

    def parse() -> Tree:
        nonlocal pos
        if pos >= len(tokens):
            raise GrammarError(f"the CSG tree {text!r} ends early: an operator lacks an operand")
        tok = tokens[pos]
        pos += 1
        if tok in _OP_ALIASES:
            left = parse()
            right = parse()
            return (_OP_ALIASES[tok], left, right)
        if tok.isdigit():
            return int(tok)
        raise GrammarError(f"token {tok!r} in the CSG tree is neither ∪, − nor a leaf index")

    tree = parse()
    if pos != len(tokens):
        raise GrammarError(f"the CSG tree {text!r} has extra tokens after position {pos}")
    leaves = sorted(leaf_indices(tree))
    if leaves != list(range(len(leaves))):
        raise GrammarError(f"the CSG tree's leaves must be 0..N-1 each once, got {leaves}")
    return tree


def leaf_indices(tree: Tree) -> list[int]:
    if isinstance(tree, int):
        return [tree]
    return leaf_indices(tree[1]) + leaf_indices(tree[2])


def operators(tree: Tree) -> list[str]:
    if isinstance(tree, int):
        return []
    return [tree[0], *operators(tree[1]), *operators(tree[2])]


def scene_rng(seed: int, *keys: object) -> random.Random:
    """A deterministic generator for (seed, keys...): str seeds hash with SHA-512 in CPython."""
    return random.Random("shad3s:" + ":".join(str(k) for k in (seed, *keys)))
