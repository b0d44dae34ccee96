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
