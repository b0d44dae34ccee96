"""Tiny datasets and recordings that the data tests write themselves."""

from __future__ import annotations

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
