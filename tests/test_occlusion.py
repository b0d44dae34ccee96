"""Occlusion detection from flow symmetry, on models whose flows are known."""

import pytest
import torch

from perceptcore.models import Deconv, KNNFlow, trunk_preset
from perceptcore.occlusion import detect_occlusion, flow_between, round_trip_errors, symmetry_error


def _constant_flow_model(dx: float) -> KNNFlow:
    """A 1-NN-FLOW whose flow is dx pixels along x for any pair of states."""
    model = KNNFlow(2, 1, trunk_preset("small", 16))
    torch.nn.init.zeros_(model.branch.head.weight)
    with torch.no_grad():
        model.branch.head.bias.copy_(torch.tensor([dx / model.flow_scale, 0.0]))
    return model.eval()


def test_flow_and_symmetry_of_a_known_flow():
    x1, x2 = torch.tensor([0.1, 0.2]), torch.tensor([-0.3, 0.4])
    model = _constant_flow_model(1.5)
    flow = flow_between(model, x1, x2)
    assert flow.shape == (2, 16, 16)
    assert torch.allclose(flow[0], torch.full((16, 16), 1.5)) and torch.allclose(flow[1], torch.zeros(16, 16))
    # Both ways the same flow: nothing comes back, every pixel is 3 px off.
    assert torch.allclose(symmetry_error(model, x1, x2), torch.full((16, 16), 3.0))
    assert torch.allclose(symmetry_error(_constant_flow_model(0.0), x1, x2), torch.zeros(16, 16))


def test_slack_lets_the_round_trip_start_near_the_landing_point():
    x1, x2 = torch.tensor([0.1, 0.2]), torch.tensor([-0.3, 0.4])
    model = _constant_flow_model(1.5)  # 3 px off without slack; each pixel of slack takes one off along x
    assert torch.allclose(symmetry_error(model, x1, x2, slack=1), torch.full((16, 16), 2.0))
    assert torch.allclose(symmetry_error(model, x1, x2, slack=2), torch.full((16, 16), 1.0))
    robot = torch.ones(16, 16, dtype=torch.bool)
    assert detect_occlusion(model, x1, x2, threshold=1.5, robot=robot).all()
    assert not detect_occlusion(model, x1, x2, threshold=1.5, robot=robot, slack=2).any()
    with pytest.raises(ValueError, match="slack must be a whole number"):
        symmetry_error(model, x1, x2, slack=-1)


def test_nearest_sampling_reads_the_back_flow_of_the_pixel_landed_nearest():
    f12 = torch.zeros(2, 4, 16)
    f12[0] = 0.4
    f21 = torch.zeros(2, 4, 16)
    f21[0, :, :8] = -0.4  # comes back on the left half; the right half does not move
    bilinear = round_trip_errors(f12, f21, (0,))[0]
    nearest = round_trip_errors(f12, f21, (0,), "nearest")[0]
    # Column 7 lands at 7.4: bilinear mixes in column 8's flow, the nearest pixel is column 7's.
    assert torch.allclose(bilinear[:, 7], torch.full((4,), 0.16)) and torch.allclose(nearest[:, 7], torch.zeros(4))
    assert torch.allclose(nearest[:, :8], torch.zeros(4, 8)) and torch.allclose(nearest[:, 8:], torch.full((4, 8), 0.4))
    # At whole-pixel flows the two read the same pixels.
    whole = f12.round() + 1
    assert torch.equal(round_trip_errors(whole, f21, (0, 1))[1], round_trip_errors(whole, f21, (0, 1), "nearest")[1])
    with pytest.raises(ValueError, match="sampling must be one of bilinear, nearest, got 'cubic'"):
        round_trip_errors(f12, f21, (0,), "cubic")


def test_detection_keeps_to_the_robot_and_the_threshold():
    x1, x2 = torch.tensor([0.1, 0.2]), torch.tensor([-0.3, 0.4])
    model = _constant_flow_model(1.5)
    robot = torch.zeros(16, 16, dtype=torch.bool)
    robot[4:8, 4:8] = True
    assert torch.equal(detect_occlusion(model, x1, x2, threshold=2.0, robot=robot), robot)
    assert not detect_occlusion(model, x1, x2, threshold=4.0, robot=robot).any()
    # Without a mask, the robot is where the flow moves pixels: here everywhere.
    assert detect_occlusion(model, x1, x2, threshold=2.0).all()
    assert not detect_occlusion(_constant_flow_model(0.0), x1, x2, threshold=0.1).any()


def test_bad_input():
    model = _constant_flow_model(1.0)
    with pytest.raises(ValueError, match="x2 must have 2 joints"):
        flow_between(model, torch.zeros(2), torch.zeros(3))
    with pytest.raises(ValueError, match="x1 contains NaN"):
        flow_between(model, torch.tensor([float("nan"), 0.0]), torch.zeros(2))
    with pytest.raises(ValueError, match="robot mask must be"):
        detect_occlusion(model, torch.zeros(2), torch.ones(2), robot=torch.ones(8, 8, dtype=torch.bool))
    with pytest.raises(ValueError, match="needs a k-NN-FLOW"):
        flow_between(Deconv(2, trunk_preset("small", 16)), torch.zeros(2), torch.ones(2))
