"""Tiny datasets and recordings that the data tests write themselves."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from perceptcore.data import sim


@pytest.fixture(scope="session")
def arm4_uniform(tmp_path_factory):
    path = tmp_path_factory.mktemp("arm4") / "uniform.h5"
    return sim.generate(path, scene="arm4", mode="uniform", n=24, image_size=32, seed=3, progress=False)


@pytest.fixture(scope="session")
def arm4_linear(tmp_path_factory):
    path = tmp_path_factory.mktemp("arm4") / "linear.h5"
    return sim.generate(
        path, scene="arm4", mode="linear", trajectories=8, frames=6, image_size=32, seed=4, depth=True, progress=False
    )


def contents(path) -> tuple[dict, dict]:
    """Every dataset's values (images' compressed chunks too) and every attribute of a store."""
    values, attrs = {}, {}

    def visit(name, item):
        attrs.update({f"{name}@{k}": v for k, v in item.attrs.items()})
        if isinstance(item, h5py.Dataset):
            values[name] = item[()]
            if item.chunks is not None and item.chunks[0] == 1:
                values[f"{name} chunks"] = [
                    item.id.read_direct_chunk((row,) + (0,) * (item.ndim - 1)) for row in range(len(item))
                ]

    with h5py.File(path, "r") as f:
        attrs.update({f"@{k}": v for k, v in f.attrs.items()})
        f.visititems(visit)
    return values, attrs


@pytest.fixture
def same_store():
    """Asserts that two stores hold the same datasets (frames' compressed chunks included) and attributes."""

    def check(a, b):
        (va, aa), (vb, ab) = contents(a), contents(b)
        assert sorted(va) == sorted(vb) and sorted(aa) == sorted(ab)
        for name in va:
            if name.endswith("chunks"):
                assert va[name] == vb[name], name
            else:
                assert np.array_equal(va[name], vb[name]), name
        for name in aa:
            assert np.array_equal(aa[name], ab[name]), name

    return check
