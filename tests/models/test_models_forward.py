import numpy as np
import pytest
import torch

import perceptcore.data as data
from perceptcore.models import CGAN, Deconv, KNNFlow, NearestNeighbor, ReferenceSet, trunk_preset
from perceptcore.models.presets import PRESETS, start_grid


@pytest.fixture(scope="module")
def refs(tiny_arm4):
    return ReferenceSet.from_dataset(data.open(tiny_arm4, split="reference"))


def test_presets():
    paper = PRESETS["paper"]
    model = KNNFlow(4, 1, paper)
    params = sum(p.numel() for p in model.parameters())
    assert 30e6 < params < 45e6, "the paper-sized branch has about 38 M parameters"
    assert trunk_preset("small", 32).channels == (32, 16)
    assert trunk_preset("small", (48, 64)).channels == (32, 16, 8)  # 8 x 6 cells doubled three times
    assert start_grid((60, 80)) == (2, 15, 20)
    assert start_grid((64, 64)) == (3, 8, 8) and start_grid((256, 256)) == (5, 8, 8)
    with pytest.raises(ValueError, match="starts the trunk at 100x75 cells"):
        trunk_preset("small", (75, 100))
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


@pytest.mark.parametrize(
    "kind", ["knnflow1", "knnflow2", "knnflow5", "knnflow1+paint", "knnflow2+paint", "deconv", "gan"]
)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_image_jacobian_matches_jacfwd(refs, kind, dtype):
    # The hand-batched tangents of Trunk.jvp (and the blend's derivative) against torch.func
    # forward mode through the same model, in the layout the checkpoints load in.
    trunk = trunk_preset("small", 32)
    if kind in ("deconv", "gan"):
        model = Deconv(4, trunk) if kind == "deconv" else CGAN(4, trunk, latent=3)
        model.normalizer.fit(refs.states)
        painter = model.painter if kind == "deconv" else model.generator
        torch.nn.init.normal_(painter.background)
        head = painter.trunk.head
    else:
        model = KNNFlow(4, int(kind[7]), trunk, paint=kind.endswith("+paint"))
        model.set_references(refs)
        model.start_background(refs)
        if model.background is not None:
            torch.nn.init.normal_(model.background)
        head = model.branch.head
    torch.nn.init.normal_(head.weight, std=0.01)  # flows of a pixel or two, confidences and colours that vary
    model = model.to(dtype).to(memory_format=torch.channels_last).eval()
    x = (refs.states[3] + 0.05).to(dtype)
    image, jacobian = model.image_jacobian(x)
    g = model.measurement_function(x)
    with torch.no_grad():
        expected = torch.func.jacfwd(g)(x).permute(3, 0, 1, 2)
        expected_image = g(x)
    assert jacobian.shape == (4, 3, 32, 32) and jacobian.dtype == dtype
    assert expected.abs().max() > 1e-4, "a zero Jacobian would pass trivially"
    tol = {"atol": 1e-12, "rtol": 1e-9} if dtype == torch.float64 else {"atol": 1e-6, "rtol": 1e-4}
    torch.testing.assert_close(jacobian, expected, **tol)
    torch.testing.assert_close(image, expected_image, **tol)


def test_trunk_jvp_has_no_rule_for_a_foreign_layer():
    trunk = Deconv(4, trunk_preset("small", 16)).painter.trunk
    trunk.fc[1] = torch.nn.Tanh()
    with pytest.raises(TypeError, match="no rule for Tanh"):
        trunk.jvp(torch.zeros(1, 4), torch.ones(4, 1, 4))


def test_deconv_and_gan_predict_in_range(tiny_arm4):
    for model in (Deconv(4, trunk_preset("small", 32)), CGAN(4, trunk_preset("small", 32))):
        out = model.predict(torch.zeros(3, 4))
        assert out.shape == (3, 3, 32, 32) and 0 <= out.min() and out.max() <= 1 + 1e-6


def test_gan_discriminator_is_spectrally_normalised():
    # Each weight's largest singular value is 1 once the power iteration has settled (in train
    # mode every forward pass takes a step of it).
    D = CGAN(4, trunk_preset("small", 32)).discriminator
    image, xn = torch.rand(2, 3, 32, 32), torch.zeros(2, 4)
    for _ in range(30):
        D(image, xn)
    weights = [m.weight for m in D.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))]
    assert len(weights) == 5
    for w in weights:
        sigma = float(torch.linalg.matrix_norm(w.detach().flatten(1), ord=2))
        assert abs(sigma - 1) < 0.05, sigma


def test_predict_rejects_bad_states(refs):
    model = NearestNeighbor(4, 32)
    model.set_references(refs)
    with pytest.raises(ValueError, match=r"states must have shape \[T, 4\], got \[3, 5\]"):
        model.predict(torch.zeros(3, 5))
    with pytest.raises(ValueError, match="NaN"):
        model.predict(torch.tensor([[0.0, np.nan, 0.0, 0.0]]))
    with pytest.raises(RuntimeError, match="no reference set"):
        KNNFlow(4, 1, trunk_preset("small", 32)).predict(torch.zeros(1, 4))


def _zero_flow(model: KNNFlow, confidence_std: float = 0.0) -> None:
    with torch.no_grad():
        model.branch.head.weight.zero_()
        model.branch.head.bias.zero_()
        if model.k > 1 and confidence_std:
            model.branch.head.weight[2].normal_(std=confidence_std)


def test_zero_flow_reproduces_the_neighbour_exactly(refs):
    model = KNNFlow(4, 1, trunk_preset("small", 32))
    model.set_references(refs)
    _zero_flow(model)
    x = refs.states[10:14] + 0.02
    idx = refs.neighbours(x, 1)
    expected = refs.images[idx[:, 0]].permute(0, 3, 1, 2).float() / 255
    assert torch.equal(model.predict(x), expected)


def test_blend_weights_sum_to_one(refs):
    # k identical references and zero flow: any convex blend returns the image itself.
    model = KNNFlow(4, 5, trunk_preset("small", 32))
    model.set_references(refs)
    _zero_flow(model, confidence_std=10.0)
    x = refs.states[:3] + 0.02
    ref_states = refs.states[refs.neighbours(x, 5)]
    image = torch.rand(3, 1, 3, 32, 32).expand(3, 5, 3, 32, 32)
    _, confidence = model.flow_and_confidence(x, ref_states)
    assert confidence.std() > 0.3, "the confidences differ from pixel to pixel and reference to reference"
    torch.testing.assert_close(model(x, ref_states, image), image[:, 0], atol=1e-6, rtol=0)


@pytest.mark.parametrize("kind", ["knnflow", "deconv", "gan"])
def test_paper_preset_shapes(kind):
    paper = PRESETS["paper"]
    model = {
        "knnflow": lambda: KNNFlow(4, 2, paper),
        "deconv": lambda: Deconv(4, paper),
        "gan": lambda: CGAN(4, paper),
    }[kind]()
    if kind == "knnflow":
        g = torch.Generator().manual_seed(0)
        model.set_references(
            ReferenceSet(
                torch.rand(4, 4, generator=g),
                torch.randint(0, 255, (4, 256, 256, 3), dtype=torch.uint8),
                torch.arange(4),
            )
        )
    out = model.predict(torch.rand(1, 4))
    assert out.shape == (1, 3, 256, 256)
    if kind == "gan":
        assert model.discriminator(out, torch.zeros(1, 4)).shape == (1,)


def test_checkpoint_round_trip_and_corrupt_files(tmp_path, refs, tiny_arm4):
    from perceptcore.models import RunConfig, build_forward, load_model, save_run
    from perceptcore.models.checkpoint import CONV_LAYOUT
    from perceptcore.training.forward import ForwardSettings

    section = ForwardSettings("knnflow", 2).resolve(4, 32)
    model = build_forward(section)
    model.set_references(refs)
    with torch.no_grad():
        model.branch.head.weight.normal_(std=0.05)  # a non-trivial flow
    config = RunConfig("forward", section.name, section, str(tiny_arm4), ["j0", "j1", "j2", "j3"])
    save_run(tmp_path / "run", model, config)
    loaded = load_model(tmp_path / "run").model
    x = refs.states[:6] + 0.03
    assert torch.equal(loaded.predict(x), model.to(memory_format=CONV_LAYOUT).predict(x))
    (tmp_path / "run" / "weights.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=r"weights.pt' cannot be loaded"):
        load_model(tmp_path / "run")
    (tmp_path / "run" / "config.json").write_text("{broken")
    with pytest.raises(ValueError, match="config.json' is not valid JSON"):
        load_model(tmp_path / "run")


def test_bfloat16_autocast_keeps_the_last_layer_float32(refs):
    # Under autocast the trunk's convolutions run in bfloat16, its head (flow, confidence, RGB)
    # in float32: outputs are float32 and near the float32 model's.
    torch.manual_seed(0)
    deconv = Deconv(4, trunk_preset("small", 32))
    knn = KNNFlow(4, 2, trunk_preset("small", 32))
    knn.set_references(refs)
    torch.nn.init.normal_(knn.branch.head.weight, std=0.05)  # flows of a few pixels
    x = refs.states[:3] + 0.05
    ref_states, ref_images = refs.gather(refs.neighbours(x, 2), torch.device("cpu"))
    for model, args in ((deconv, (x,)), (knn, (x, ref_states, ref_images))):
        with torch.no_grad():
            exact = model(*args)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                mixed = model(*args)
        assert mixed.dtype == torch.float32
        assert 0 < float((mixed - exact).abs().max()) < 0.05
    with torch.autocast("cpu", dtype=torch.bfloat16):
        flow, confidence = knn.flow_and_confidence(x, ref_states)
    assert flow.dtype == confidence.dtype == torch.float32


@pytest.mark.parametrize("kind", ["deconv", "gan"])
def test_runs_saved_before_the_painter_had_a_background_load_unchanged(kind):
    # Such runs stored the trunk's weights at trunk.* (DECONV) or generator.* (GAN) and painted
    # sigmoid(trunk(x)): the same as a painter with a zero background.
    config = trunk_preset("small", 16)
    source = Deconv(4, config) if kind == "deconv" else CGAN(4, config)
    old_prefix, new_prefix = ("trunk.", "painter.trunk.") if kind == "deconv" else ("generator.", "generator.trunk.")
    old = {
        key.replace(new_prefix, old_prefix): value
        for key, value in source.state_dict().items()
        if not key.endswith("background")
    }
    assert any(key.startswith(f"{old_prefix}fc.") for key in old)
    loaded = Deconv(4, config) if kind == "deconv" else CGAN(4, config)
    torch.nn.init.normal_((loaded.painter if kind == "deconv" else loaded.generator).background)
    loaded.load_state_dict(old)
    x = torch.randn(3, 4)
    torch.testing.assert_close(loaded.predict(x), source.predict(x), rtol=0, atol=0)


def test_painting_knnflow_starts_with_the_reference_median_and_can_take_over(refs):
    model = KNNFlow(4, 2, trunk_preset("small", 32), paint=True)
    model.set_references(refs)
    model.start_background(refs)
    median = refs.images.float().median(dim=0).values.permute(2, 0, 1) / 255
    torch.testing.assert_close(torch.sigmoid(model.background.detach()), median.clamp(0.01, 0.99))
    x = refs.states[:3] + 0.05
    torch.nn.init.zeros_(model.branch.head.weight)  # untrained, without the head's symmetry-breaking noise
    ref_states, ref_images = refs.gather(refs.neighbours(x, 2), torch.device("cpu"))
    # The two nearest references and the background, weighed evenly.
    torch.testing.assert_close(model.predict(x), (ref_images.sum(1) + median.clamp(0.01, 0.99)) / 3)
    with torch.no_grad():
        model.branch.head.bias[3] = 30.0  # the painted image's logit
        model.branch.head.bias[4] = 2.0  # and more red
    painted = torch.sigmoid(model.background + torch.tensor([2.0, 0.0, 0.0]).view(3, 1, 1)).detach()
    torch.testing.assert_close(model.predict(x), painted.expand(3, -1, -1, -1), atol=1e-3, rtol=0)
