"""Tiny datasets and recordings that the data tests write themselves."""

from __future__ import annotations

import pytest

from perceptcore.data import sim


@pytest.fixture(scope="session")
def arm4_uniform(tmp_path_factory):
    path = tmp_path_factory.mktemp("arm4") / "uniform.h5"
    return sim.generate(path, scene="arm4", mode="uniform", n=24, size=32, seed=3, progress=False)


@pytest.fixture(scope="session")
def arm4_linear(tmp_path_factory):
    path = tmp_path_factory.mktemp("arm4") / "linear.h5"
    return sim.generate(path, scene="arm4", mode="linear", trajectories=8, frames=6, size=32, seed=4, depth=True,
                        progress=False)  # fmt: skip


@pytest.fixture
def leftovers():
    """Files in a folder, temporary ones included: after a failed command there must be none."""
    return lambda folder: sorted(p.name for p in folder.iterdir())


@pytest.fixture
def error_line(capsys):
    """The CLI's last stderr line (progress bars come before it), checked to be a plain error
    line with no traceback."""

    def read() -> str:
        err = capsys.readouterr().err
        assert "Traceback" not in err
        line = err.strip().splitlines()[-1]
        assert line.startswith("perceptcore: error: "), err
        return line

    return read
