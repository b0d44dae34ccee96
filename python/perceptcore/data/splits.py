"""Named, trajectory-disjoint splits of a dataset.

A split spec is ``name=size,...``: a size with a decimal point is a fraction of the trajectories,
an integer is a number of trajectories (a frame of a ``uniform`` dataset is its own trajectory, so
there it counts frames). Trajectories are dealt out in a seeded random order.
"""

from __future__ import annotations

import numpy as np

from ..settings import SettingError

SPLIT_NAMES = ("reference", "train", "val", "test")
DEFAULT_SPLITS = "reference=0.3,train=0.5,val=0.1,test=0.1"


def parse_splits(spec: str) -> dict[str, float | int]:
    """Parses ``name=size,...`` into {name: fraction (float) or count (int)}."""
    sizes: dict[str, float | int] = {}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in SPLIT_NAMES:
            raise SettingError(f"`splits`: {item!r} is not name=size with a name in {', '.join(SPLIT_NAMES)}")
        if name in sizes:
            raise SettingError(f"`splits`: {name!r} is given twice")
        try:
            size: float | int = float(value) if "." in value else int(value)
        except ValueError:
            raise SettingError(f"`splits`: size {value!r} of {name!r} is not a number") from None
        if not (size >= 0 and np.isfinite(size)) or (isinstance(size, float) and size > 1):
            raise SettingError(f"`splits`: size {value!r} of {name!r} must be a count >= 0 or a fraction in [0, 1]")
        sizes[name] = size
    if not sizes:
        raise SettingError(f"`splits`: {spec!r} names no split")
    fractions = sum(v for v in sizes.values() if isinstance(v, float))
    if fractions > 1 + 1e-9:
        raise SettingError(f"`splits`: the fractions in {spec!r} add up to {fractions:g} > 1")
    return sizes


def assign_splits(
    trajectory: np.ndarray, sizes: dict[str, float | int], seed: int, ids: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Deals whole trajectories out to the splits and returns each split's sorted frame indices.

    Counts are taken first, then fractions of the trajectories left, rounded by largest
    remainder; a split with a non-zero fraction gets at least one trajectory while any are left.
    ``ids``: the trajectories to deal out (default: those in ``trajectory``), where the frames
    are a shard of a larger store, so that each shard's splits are the whole store's. Raises
    ValueError when the counts ask for more trajectories than exist.
    """
    ids = np.unique(trajectory if ids is None else ids)
    order = np.random.default_rng(seed).permutation(len(ids))
    counts = {name: size for name, size in sizes.items() if isinstance(size, int)}
    rest = len(ids) - sum(counts.values())
    if rest < 0:
        raise SettingError(f"`splits` asks for {sum(counts.values())} trajectories but the data has {len(ids)}")
    exact = {name: size * rest for name, size in sizes.items() if isinstance(size, float)}
    rounded = {name: int(np.floor(v)) for name, v in exact.items()}
    left = min(int(np.floor(sum(exact.values()) + 0.5)), rest) - sum(rounded.values())
    # Empty non-zero splits first, then by largest remainder.
    for name in sorted(exact, key=lambda n: (rounded[n] > 0 or exact[n] == 0, rounded[n] - exact[n])):
        if left <= 0:
            break
        if exact[name] > 0:
            rounded[name] += 1
            left -= 1
    sizes_now = {**counts, **rounded}
    splits: dict[str, np.ndarray] = {}
    start = 0
    for name in SPLIT_NAMES:
        if name not in sizes_now:
            continue
        chosen = ids[order[start : start + sizes_now[name]]]
        start += sizes_now[name]
        splits[name] = np.flatnonzero(np.isin(trajectory, chosen)).astype(np.int64)
    return splits
