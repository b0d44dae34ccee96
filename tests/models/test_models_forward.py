import numpy as np
import pytest
import torch

import perceptcore.data as data
from perceptcore.models import CGAN, Deconv, KNNFlow, NearestNeighbor, ReferenceSet, trunk_preset
from perceptcore.models.presets import PRESETS


@pytest.fixture(scope="module")
def refs(tiny_arm4):
    return ReferenceSet.from_dataset(data.open(tiny_arm4, split="reference"))


def test_presets():
    paper = PRESETS["paper"]
    model = KNNFlow(4, 1, paper)
    params = sum(p.numel() for p in model.parameters())
    assert 30e6 < params < 45e6, "the paper-sized branch has about 38 M parameters"
    assert trunk_preset("small", 32).channels == (32, 16)
    with pytest.raises(ValueError, match="8 times a power of two"):
        trunk_preset("small", 48)
    with pytest.raises(ValueError, match="unknown preset"):
        trunk_preset("huge")


def test_untrained_knnflow_is_nearest_neighbour(refs, tiny_arm4):
    # The flow head starts near zero, so 1-NN-FLOW begins as plain 1-NN.
    test = data.open(tiny_arm4, split="test")
    flow = KNNFlow(4, 1, trunk_preset("small", 32))
    flow.set_references(refs)
    nn = NearestNeighbor(4, 32)
    nn.set_references(refs)
    a, b = flow.predict(test.states), nn.predict(test.states)
    assert a.shape == (len(test), 3, 32, 32)
    assert (a - b).abs().max() < 0.02


def test_nearest_neighbour_returns_the_nearest_reference_image(refs):
    nn = NearestNeighbor(4, 32)
    nn.set_references(refs)
    out = nn.predict(refs.states[:5])
    assert torch.equal(out, refs.images[:5].permute(0, 3, 1, 2).float() / 255)


@pytest.mark.parametrize("k", [1, 2, 5])
def test_knnflow_blend_shapes_and_softmax(refs, k):
    model = KNNFlow(4, k, trunk_preset("small", 32))
    model.set_references(refs)
    x = refs.states[:3] + 0.01
    idx = refs.neighbours(x, k)
    ref_states, ref_images = refs.gather(idx, torch.device("cpu"))
    assert ref_states.shape == (3, k, 4) and ref_images.shape == (3, k, 3, 32, 32)
    flow, confidence = model.flow_and_confidence(x, ref_states)
    assert flow.shape == (3, k, 2, 32, 32)
    assert (confidence is None) == (k == 1)
    out = model(x, ref_states, ref_images)
    # A per-pixel convex combination of the warped references stays inside their range.
    assert out.shape == (3, 3, 32, 32) and 0 <= out.min() and out.max() <= 1 + 1e-6
    # The k references come from distinct trajectories.
    traj = refs.trajectory[idx]
    assert all(len(set(row.tolist())) == k for row in traj)


def test_gradients_reach_the_branch_through_the_warp(refs):
    model = KNNFlow(4, 2, trunk_preset("small", 32))
    model.set_references(refs)
    x = refs.states[:4] + 0.05
    ref_states, ref_images = refs.gather(refs.neighbours(x, 2), torch.device("cpu"))
    model(x, ref_states, ref_images).square().mean().backward()
    assert model.branch.head.weight.grad.abs().sum() > 0
    assert model.branch.fc[0].weight.grad.abs().sum() > 0


def test_jacobian_wrt_state_by_forward_mode(refs):
    # The EKF needs d image / d state through the branch and the warp by forward-mode AD.
    model = KNNFlow(4, 2, trunk_preset("small", 32)).double()
    model.set_references(refs)
    x = refs.states[:1].double() + 0.05
    ref_states, ref_images = refs.gather(refs.neighbours(x, 2), torch.device("cpu"))
    f = lambda s: model(s, ref_states.double(), ref_images.double())  # noqa: E731
    J = torch.func.jacfwd(f)(x)
    eps = 1e-6
    for j in range(4):
        e = torch.zeros_like(x)
        e[0, j] = eps
        fd = (f(x + e) - f(x - e)) / (2 * eps)
        torch.testing.assert_close(J[..., 0, j], fd, atol=1e-5, rtol=1e-4)


def test_deconv_and_gan_predict_in_range(tiny_arm4):
    for model in (Deconv(4, trunk_preset("small", 32)), CGAN(4, trunk_preset("small", 32))):
        out = model.predict(torch.zeros(3, 4))
        assert out.shape == (3, 3, 32, 32) and 0 <= out.min() and out.max() <= 1 + 1e-6


def test_predict_rejects_bad_states(refs):
    model = NearestNeighbor(4, 32)
    model.set_references(refs)
    with pytest.raises(ValueError, match=r"states must have shape \[T, 4\], got \[3, 5\]"):
        model.predict(torch.zeros(3, 5))
    with pytest.raises(ValueError, match="NaN"):
        model.predict(torch.tensor([[0.0, np.nan, 0.0, 0.0]]))
    with pytest.raises(RuntimeError, match="no reference set"):
        KNNFlow(4, 1, trunk_preset("small", 32)).predict(torch.zeros(1, 4))
