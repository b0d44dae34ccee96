"""The inverse CNN: shapes for both presets, input checks, checkpoints, the variance output."""

import dataclasses

import pytest
import torch

from perceptcore.models import (
    INVERSE_PRESETS,
    InverseCNN,
    InverseConfig,
    InverseModelConfig,
    build_inverse,
    inverse_preset,
)
from perceptcore.models.inverse import spatial_soft_argmax
from perceptcore.settings import from_dict, to_dict
from perceptcore.training.inverse import gaussian_nll


@pytest.mark.parametrize("preset", ["small", "paper"])
def test_shapes_of_both_presets(preset):
    config = INVERSE_PRESETS[preset]
    with torch.device("meta"):  # the paper's CNN has 10^8 weights: shapes only
        net = InverseCNN(4, config)
        out = net(torch.empty(2, 3, *config.image_size))
    assert out.shape == (2, 4)
    assert len([m for m in net.features if isinstance(m, torch.nn.Conv2d)]) == 5
    assert len([m for m in net.head if isinstance(m, torch.nn.Linear)]) == 4
    assert any(isinstance(m, torch.nn.Dropout) for m in net.head)


def test_predict_takes_float_or_uint8_and_returns_radians():
    net = InverseCNN(3, inverse_preset("small", 32))
    net.normalizer.mean.copy_(torch.tensor([1.0, -2.0, 0.5]))
    net.normalizer.scale.zero_()  # output = the mean, whatever the image
    images = torch.rand(5, 3, 32, 32)
    assert torch.allclose(net.predict(images), net.normalizer.mean.expand(5, 3))
    as_bytes = (images * 255).round().byte().permute(0, 2, 3, 1)
    assert net.predict(as_bytes).shape == (5, 3)


def test_predict_runs_in_eval_mode_and_leaves_the_mode_as_it_found_it():
    torch.manual_seed(0)
    net = InverseCNN(3, inverse_preset("small", 32))
    net.train()(torch.rand(8, 3, 32, 32))  # the batch norms' running statistics move off their start
    images = torch.rand(2, 3, 32, 32)
    in_training = net.predict(images)
    assert net.training and all(m.training for m in net.modules())
    in_eval = net.eval().predict(images)
    assert not any(m.training for m in net.modules())
    torch.testing.assert_close(in_training, in_eval, rtol=0, atol=0)
    assert not torch.allclose(in_training, net.train()(images)), "a batch's own statistics give another answer"


@pytest.mark.parametrize(
    ("images", "message"),
    [
        (torch.rand(2, 3, 16, 16), r"\[T, 3, 32, 32\] for this 32px model"),
        (torch.rand(3, 32, 32), r"\[T, 3, 32, 32\]"),
        (torch.full((1, 3, 32, 32), float("nan")), "NaN"),
        (torch.zeros(1, 32, 32, 4, dtype=torch.uint8), r"\[T, H, W, 3\]"),
    ],
)
def test_predict_rejects_bad_images(images, message):
    with pytest.raises(ValueError, match=message):
        InverseCNN(4, inverse_preset("small", 32)).predict(images)


def test_config_round_trip_and_checks():
    config = inverse_preset("small", 48)
    assert from_dict(InverseConfig, to_dict(config), "cnn") == config
    net = build_inverse(InverseModelConfig(2, 48, config))
    assert net.predict(torch.rand(1, 3, 48, 48)).shape == (1, 2)
    wide = inverse_preset("small", (48, 64))  # (height, width)
    assert from_dict(InverseConfig, to_dict(wide), "cnn") == wide and wide.image_size == (48, 64)
    assert build_inverse(InverseModelConfig(2, (48, 64), wide)).predict(torch.rand(1, 3, 48, 64)).shape == (1, 2)
    with pytest.raises(ValueError, match=r"\[T, 3, 48, 64\]"):
        build_inverse(InverseModelConfig(2, (48, 64), wide)).predict(torch.rand(1, 3, 64, 48))
    with pytest.raises(ValueError, match="5 convolutions"):
        InverseConfig(64, config.convs[:4], config.fc)
    with pytest.raises(ValueError, match="too small"):
        InverseCNN(2, inverse_preset("paper", 8))
    with pytest.raises(ValueError, match="too small"):
        InverseCNN(2, inverse_preset("small", 2))
    with pytest.raises(ValueError, match="unknown inverse head"):
        dataclasses.replace(config, head="pooled")
    with pytest.raises(ValueError, match="unknown preset"):
        inverse_preset("huge")


def test_configs_saved_before_the_head_option_load_as_flatten():
    saved = to_dict(inverse_preset("paper", 64))
    del saved["head"]
    assert from_dict(InverseConfig, saved, "cnn").head == "flatten"


def test_spatial_soft_argmax_finds_each_maps_peak():
    maps = torch.zeros(2, 3, 5, 7)
    maps[0, 0, 0, 0] = maps[0, 1, 4, 6] = maps[1, 2, 2, 3] = 50.0  # peaks: top left, bottom right, centre
    points = spatial_soft_argmax(maps)  # [x0 x1 x2 y0 y1 y2]
    assert points.shape == (2, 6)
    assert torch.allclose(points[0, [0, 3]], torch.tensor([-1.0, -1.0]), atol=1e-4)
    assert torch.allclose(points[0, [1, 4]], torch.tensor([1.0, 1.0]), atol=1e-4)
    assert torch.allclose(points[1, [2, 5]], torch.zeros(2), atol=1e-4)
    assert torch.allclose(points[1, [0, 3]], torch.zeros(2), atol=1e-6)  # a flat map: its mean is the centre


def test_the_keypoint_head_learns_a_joint_from_where_a_blob_is():
    torch.manual_seed(0)
    net = InverseCNN(1, dataclasses.replace(inverse_preset("small", 32), dropout=0.0))
    x = torch.rand(32, 1) * 2 - 1  # the joint: the blob's column
    cols = torch.arange(32).float()
    centre = (x + 1) / 2 * 24 + 4
    blob = torch.exp(-((cols - centre) ** 2) / 8)  # [32, 32]
    images = blob[:, None, None, :].expand(32, 3, 32, 32).contiguous()
    net.normalizer.mean.zero_()
    net.normalizer.scale.fill_(1.0)
    optimiser = torch.optim.Adam(net.parameters(), lr=3e-3)
    first = None
    for _ in range(40):
        loss = torch.nn.functional.mse_loss(net(images), x)
        first = loss.item() if first is None else first
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert loss.item() < 0.1 * first


def test_bfloat16_autocast_keeps_the_head_float32():
    # The convolutions run in bfloat16; the keypoints and the FC layers in float32.
    torch.manual_seed(0)
    net = InverseCNN(4, inverse_preset("small", 32)).eval()
    images = torch.rand(4, 3, 32, 32)
    dtypes = {}
    for name, module in [("conv", net.features[0]), *((f"fc{i}", m) for i, m in enumerate(net.head))]:
        module.register_forward_hook(lambda m, args, out, name=name: dtypes.__setitem__(name, out.dtype))
    with torch.no_grad():
        exact = net(images)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            mixed = net(images)
    assert dtypes.pop("conv") == torch.bfloat16
    assert set(dtypes.values()) == {torch.float32}
    assert mixed.dtype == torch.float32
    assert 0 < float((mixed - exact).abs().max()) < 0.05


def test_a_variance_cnn_keeps_forward_and_predict_and_adds_its_variance():
    config = dataclasses.replace(inverse_preset("small", 32), variance=True)
    net = InverseCNN(3, config).eval()
    net.normalizer.scale.fill_(0.5)
    images = torch.rand(5, 3, 32, 32)
    mean, log_variance = net(images, log_variance=True)
    assert net(images).shape == mean.shape == log_variance.shape == (5, 3)
    z, variance = net.predict_with_variance(images)
    assert torch.allclose(z, net.predict(images)) and torch.allclose(z, mean, atol=1e-6)
    assert torch.allclose(variance, 0.25 * log_variance.exp(), rtol=1e-5)  # radians², by the scale squared
    assert InverseCNN(3, inverse_preset("small", 32))(images, log_variance=True)[1] is None
    with pytest.raises(ValueError, match="--uncertainty"):
        InverseCNN(3, inverse_preset("small", 32)).predict_with_variance(images)


def test_the_variance_learns_which_images_give_a_noisy_joint():
    # The joint is the blob's column; where the blob is wide the label is noisy (sd 0.5). At 16 px
    # the variance separates the two kinds for every seed tried (0 to 2); at 32 px, for one.
    torch.manual_seed(0)
    net = InverseCNN(1, dataclasses.replace(inverse_preset("small", 16), head="flatten", variance=True))
    net.normalizer.mean.zero_()
    net.normalizer.scale.fill_(1.0)
    x = torch.rand(64, 1) * 2 - 1
    noisy = torch.arange(64) % 2 == 1
    cols = torch.arange(16).float()
    width = torch.where(noisy, 15.0, 1.0)[:, None]
    blob = torch.exp(-((cols - ((x + 1) / 2 * 12 + 2)) ** 2) / width)
    images = blob[:, None, None, :].expand(64, 3, 16, 16).contiguous()
    optimiser = torch.optim.Adam(net.parameters(), lr=2e-3)
    for _ in range(150):
        labels = x + noisy[:, None] * 0.5 * torch.randn(64, 1)
        mean, log_variance = net(images, log_variance=True)
        error = mean - labels
        loss = error.pow(2).mean() + gaussian_nll(error.detach(), log_variance)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    variance = net.predict_with_variance(images)[1].flatten()
    assert variance[noisy].median() > 5 * variance[~noisy].median()


def test_gaussian_nll_is_least_at_the_errors_second_moment():
    error = torch.tensor([[0.3], [-0.1], [0.2]])
    best = torch.log(error.pow(2).mean())
    values = [float(gaussian_nll(error, torch.full((3, 1), best + d))) for d in (-0.5, 0.0, 0.5)]
    assert values[1] < values[0] and values[1] < values[2]
