"""The train/val/test split by instance: the one rule, stored with the dataset (root attribute `splits`).

Instances (asset ids) of a category are assigned one at a time, each to the split that is furthest behind its
target fraction; an assigned instance never moves, so appending instances keeps every old one where it was.
Categories are independent. The assignment is stored in the dataset when an asset is first added
(`contactart_data.store`), and the loaders read it (`contactart_data.loaders.index.resolve_splits`).

Stores written before the rule existed carry no `splits` attribute; their loaders keep the hash split
`hash_split`, which is unchanged.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from fractions import Fraction
from typing import Any

from contactart_data.conventions.seeds import stable_unit
from contactart_data.errors import ContactArtError

SPLITS = ("train", "val", "test")
RULE = "largest-deficit-v1"
# 3/4, 1/8, 1/8: the smallest fractions that give 16 instances (a category of the reference dataset) exactly
# 12/2/2 and 8 instances 6/1/1 under this rule; 1/8 is also exact in binary, so no rounding decides a tie.
# Counts by number of instances n: 1 -> 1/0/0, 2 -> 1/1/0, 4 -> 2/1/1, 8 -> 6/1/1, 12 -> 8/2/2, 16 -> 12/2/2.
# The hash split's 0.8/0.1/0.1 gave laptop 14/2/0 (no test instance) and safe 9/1/6 on contactart5.
FRACTIONS = (0.75, 0.125, 0.125)
# The fractions of the hash split of stores without a `splits` attribute (`hash_split`).
HASH_FRACTIONS = (0.8, 0.1, 0.1)


def check_fractions(fractions: Iterable[float]) -> tuple[float, float, float]:
    """Three non-negative numbers (train, val, test) with a positive sum; ContactArtError otherwise."""
    try:
        out = tuple(float(f) for f in fractions)
    except (TypeError, ValueError):
        raise ContactArtError(f"split fractions must be three numbers, got {fractions!r}") from None
    if len(out) != len(SPLITS) or min(out) < 0 or sum(out) <= 0:
        raise ContactArtError(f"split fractions must be three non-negative numbers with a positive sum, got {out}")
    return out  # type: ignore[return-value]


def split_key(split_seed: int, asset_id: str) -> tuple[float, str]:
    """The order in which new instances of one commit are assigned: stable_unit(seed, id), then the id."""
    return stable_unit(int(split_seed), asset_id), asset_id


def next_split(counts: Mapping[str, int], fractions: Iterable[float] = FRACTIONS) -> str:
    """The split with the largest deficit f_s * n - c_s (n instances assigned so far, c_s of them in split s);
    ties go to the earlier of train, val, test."""
    weights = _weights(fractions)
    n = sum(int(counts.get(s, 0)) for s in SPLITS)
    deficits = [w * n - int(counts.get(s, 0)) for s, w in zip(SPLITS, weights, strict=True)]
    # max() keeps the first of equal deficits; exact rationals make ties exact on every machine.
    return SPLITS[max(range(len(SPLITS)), key=lambda k: deficits[k])]


def assign_splits(
    assigned: Mapping[str, str], new_ids: Iterable[str], split_seed: int, fractions: Iterable[float] = FRACTIONS
) -> dict[str, str]:
    """The assignment of one category after adding `new_ids`: the `assigned` ones as they were, then each new id
    (in `split_key` order; ids already assigned are skipped) to `next_split` of the counts so far."""
    out = dict(assigned)
    for asset_id, split in out.items():
        if split not in SPLITS:
            raise ContactArtError(f"asset {asset_id!r} has split {split!r}; splits are {', '.join(SPLITS)}")
    counts = split_counts(out)
    fractions = check_fractions(fractions)
    for asset_id in sorted({a for a in new_ids if a not in out}, key=lambda a: split_key(split_seed, a)):
        split = next_split(counts, fractions)
        out[asset_id] = split
        counts[split] += 1
    return out


def assign_by_category(
    assigned: Mapping[str, Mapping[str, str]], new_ids: Mapping[str, Iterable[str]], split_seed: int,
    fractions: Iterable[float] = FRACTIONS,
) -> dict[str, dict[str, str]]:
    """`assign_splits` per category: {category: {asset id: split}}; each category on its own."""
    out = {c: dict(a) for c, a in assigned.items()}
    for category, ids in new_ids.items():
        out[category] = assign_splits(out.get(category, {}), ids, split_seed, fractions)
    return out


def split_counts(assigned: Mapping[str, str]) -> dict[str, int]:
    """How many instances each split holds: {"train": n, "val": n, "test": n}."""
    counts = dict.fromkeys(SPLITS, 0)
    for split in assigned.values():
        counts[split] = counts.get(split, 0) + 1
    return counts


def splits_attr(assigned: Mapping[str, Mapping[str, str]], split_seed: int,
                fractions: Iterable[float] = FRACTIONS) -> dict[str, Any]:
    """The stored form: {"rule", "fractions", "seed", "assigned": {category: {asset id: split}}}, ids sorted."""
    return {
        "rule": RULE,
        "fractions": list(check_fractions(fractions)),
        "seed": int(split_seed),
        "assigned": {c: {a: assigned[c][a] for a in sorted(assigned[c])} for c in sorted(assigned)},
    }


def read_splits_attr(attr: Mapping[str, Any]) -> tuple[dict[str, dict[str, str]], int, tuple[float, float, float]]:
    """(assigned by category, seed, fractions) of a stored `splits` attribute; ContactArtError for a rule this
    version does not know (a newer contactart_data wrote it)."""
    if attr.get("rule") != RULE:
        raise ContactArtError(f"split rule {attr.get('rule')!r} is unknown to this contactart_data (knows {RULE}); "
                              "upgrade contactart_data")
    assigned = {str(c): {str(a): str(s) for a, s in ids.items()} for c, ids in attr.get("assigned", {}).items()}
    return assigned, int(attr["seed"]), check_fractions(attr["fractions"])


def hash_split(split_seed: int, asset_id: str, fractions: Iterable[float] = HASH_FRACTIONS) -> str:
    """The split of stores without a `splits` attribute: stable_unit(seed, id) against the cumulative fractions.

    Depends only on (seed, id), so appending never moves an instance, but the counts are only expected ones:
    0.8/0.1/0.1 gave laptop 14/2/0 on the 16 instances of contactart5."""
    u = stable_unit(int(split_seed), asset_id)
    f = check_fractions(fractions)
    total, edge = sum(f), 0.0
    for name, part in zip(SPLITS, f, strict=True):
        edge += part / total
        if u < edge:
            return name
    return SPLITS[-1]


def _weights(fractions: Iterable[float]) -> list[Fraction]:
    # Fraction(repr) reads 0.1 as exactly 1/10, so deficits of decimal fractions tie where they should.
    f = [Fraction(repr(x)) for x in check_fractions(fractions)]
    total = sum(f)
    return [x / total for x in f]
