"""Model files of several cameras: written and read back camera by camera, refused where their
parts do not fit, tracked with each camera's estimate fused and an inconsistent camera left out;
and a one-camera file written before several cameras existed still loads and tracks as it did."""

from pathlib import Path

import numpy as np
import pytest
import torch

import perceptcore
from perceptcore.models import build_forward, build_inverse
from perceptcore.tracking import PixelNoise
from perceptcore.training.forward import ForwardSettings
from perceptcore.training.inverse import InverseSettings

FIXTURES = Path(__file__).parent / "data" / "fixtures"


@pytest.mark.parametrize("method", ["hybrid", "ekf", "inverse"])
def test_a_one_camera_model_file_of_format_3_tracks_as_it_did(method):
    # model_v3.pcm and its tracks were written by perceptcore before model files of several cameras.
    recorded = np.load(FIXTURES / "model_v3_tracks.npz")
    model = perceptcore.load(FIXTURES / "model_v3.pcm")
    assert model.format_version == 3 and model.others == [] and list(model.views) == [None]
    tracker = perceptcore.Tracker(model, method)
    estimates = [tracker.update(frame, float(t)) for frame, t in zip(recorded["frames"], recorded["times"])]
    assert np.allclose(np.stack([e.x for e in estimates]), recorded[f"{method}_x"], rtol=1e-6, atol=1e-9)
    assert np.allclose(np.stack([e.std for e in estimates]), recorded[f"{method}_std"], rtol=1e-6, atol=1e-9)


def _inverse_model(camera, size, seed):
    torch.manual_seed(seed)
    config = InverseSettings().resolve(2, size)
    return perceptcore.PerceptModel(
        ["shoulder", "elbow"],
        size,
        np.array([-1.0, -1.0]),
        np.array([1.0, 1.0]),
        inverse=build_inverse(config).eval(),
        inverse_config=config,
        inverse_covariance=(0.01 + seed) * torch.eye(2, dtype=torch.float64),
        camera=camera,
        info={"calibration": {"inverse_val_rmse_deg": [float(seed), 1.0]}},
    )


def test_a_model_file_of_two_cameras_reads_back_each_camera(tmp_path):
    first, side = _inverse_model("front", (16, 16), 0), _inverse_model("side", (16, 24), 1)
    model = perceptcore.PerceptModel(**{**first.__dict__, "others": [side], "gamma": 1e-3})
    path = model.save(tmp_path / "two.pcm")
    back = perceptcore.load(path)
    assert back.format_version == 4 and list(back.views) == ["front", "side"]
    assert back.describe().endswith("2 cameras: front (16px), side (24x16)")
    view = back.view("side")
    assert view.image_size == (16, 24) and view.gamma == 1e-3 and np.array_equal(view.joint_low, back.joint_low)
    assert torch.equal(view.inverse_covariance, side.inverse_covariance)
    assert view.info["calibration"]["inverse_val_rmse_deg"] == [1.0, 1.0]
    frames = {"front": np.random.randint(0, 256, (16, 16, 3), np.uint8)}
    frames["side"] = np.random.randint(0, 256, (16, 24, 3), np.uint8)
    assert torch.equal(view.inverse.predict(frames["side"][None]), side.inverse.predict(frames["side"][None]))
    tracker = perceptcore.Tracker(back, "inverse")
    fused = tracker.update(frames)
    (z0, R0), (z1, R1) = tracker.camera_estimates["front"], tracker.camera_estimates["side"]
    information = torch.linalg.inv(R0) + torch.linalg.inv(R1)
    expected = torch.linalg.solve(information, torch.linalg.solve(R0, z0) + torch.linalg.solve(R1, z1))
    assert np.allclose(fused.x, expected.numpy()) and np.allclose(fused.P, torch.linalg.inv(information).numpy())
    alone = tracker.update({"side": frames["side"]})  # the front camera's frame is missing
    assert list(tracker.camera_estimates) == ["side"] and np.allclose(alone.x, z1.numpy())
    with pytest.raises(ValueError, match="no camera 'top'; its cameras: front, side"):
        tracker.update({"top": frames["side"]})
    with pytest.raises(ValueError, match="no camera 'top'; its cameras: front, side"):
        back.view("top")
    one = perceptcore.load(first.save(tmp_path / "one.pcm"))
    assert one.format_version == 3 and list(one.views) == ["front"]


def test_cameras_of_a_model_file_must_fit_together():
    first, side = _inverse_model("front", (16, 16), 0), _inverse_model("front", (16, 16), 1)
    with pytest.raises(ValueError, match="distinct names"):
        perceptcore.PerceptModel(**{**first.__dict__, "others": [side]})
    other = _inverse_model("side", (16, 16), 1)
    other.joint_names = ["shoulder", "wrist"]
    with pytest.raises(ValueError, match="joints"):
        perceptcore.PerceptModel(**{**first.__dict__, "others": [other]})


def _constant_camera(camera, value):
    """A camera's model whose inverse CNN says ``value`` of every frame, with an untrained DECONV."""
    model = _inverse_model(camera, (16, 16), 0)
    last = [layer for layer in model.inverse.head if isinstance(layer, torch.nn.Linear)][-1]
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)
    model.inverse.normalizer.mean.copy_(torch.tensor(value))
    config = ForwardSettings("deconv").resolve(2, (16, 16))
    model.forward, model.forward_config = build_forward(config).eval(), config
    model.pixel_noise = PixelNoise(torch.zeros(3 * 16 * 16, 0), torch.zeros(0), 1e-4)
    return model


def test_a_camera_whose_estimate_disagrees_with_the_others_is_left_out_of_the_step_as_the_images_say():
    """Frames rendered at the truth by each camera's forward model: a camera knocked askew is
    left out, also once the track's prediction sides with it; both agreeing leave none out."""
    truth, askew = [0.1, -0.1], [0.8, 0.8]
    front, side = _constant_camera("front", truth), _constant_camera("side", truth)
    model = perceptcore.PerceptModel(**{**front.__dict__, "others": [side], "gamma": 1e-4})
    tracker = perceptcore.Tracker(model, "hybrid")
    with torch.no_grad():
        state = torch.tensor([truth])
        frames = {
            v.camera: (v.forward.render(state)[0].permute(1, 2, 0) * 255).round().byte().numpy() for v in (front, side)
        }
    for _ in range(4):
        tracker.update(frames)
        assert tracker.left_out == []
    side.inverse.normalizer.mean.copy_(torch.tensor(askew))  # the side camera is knocked askew
    estimate = tracker.update(frames)
    assert tracker.left_out == ["side"] and list(tracker.images) == ["front", "side"]
    assert np.allclose(estimate.x, truth, atol=0.02)
    tracker.filter.restart(torch.tensor(askew, dtype=torch.float64), 1e-4 * torch.eye(2, dtype=torch.float64))
    tracker.update(frames)  # the prediction sides with the side camera; the images do not
    assert tracker.left_out == ["side"]
    front.inverse.normalizer.mean.copy_(torch.tensor(askew))  # both agree: the track is what is off
    tracker.update(frames)
    assert tracker.left_out == []
