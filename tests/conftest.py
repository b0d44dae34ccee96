import numpy as np
import pytest
import torch


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    np.random.seed(0)


@pytest.fixture(scope="session")
def tiny_arm4(tmp_path_factory):
    """A tiny arm4 dataset for the model and experiment tests: 32 px, 160 frames."""
    from perceptcore.data import sim

    path = tmp_path_factory.mktemp("arm4") / "arm4.h5"
    return sim.generate(path, scene="arm4", mode="uniform", n=160, size=32, seed=5, progress=False,
                        splits="reference=0.4,train=0.4,val=0.1,test=0.1")  # fmt: skip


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
