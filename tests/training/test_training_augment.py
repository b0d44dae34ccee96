"""Distractor augmentation for the inverse model: the shapes it paints and its use in training."""

import json
import math

import pytest
import torch

from perceptcore.cli import main
from perceptcore.training.augment import DistractorPaster, _box, _ellipse, _hand


def _grid(size: int):
    ys = torch.arange(size, dtype=torch.float32)[:, None] + 0.5
    xs = torch.arange(size, dtype=torch.float32)[None, :] + 0.5
    return xs - size / 2, ys - size / 2


def _area(distance: torch.Tensor) -> float:
    return float((0.5 - distance).clamp(0, 1).sum())


def test_each_shape_covers_its_area():
    u, v = _grid(128)
    a, b = torch.tensor(20.0), torch.tensor(8.0)
    assert _area(_box(u, v, a, b)) == pytest.approx(4 * 20 * 8, rel=0.02)
    assert _area(_ellipse(u, v, a, b)) == pytest.approx(math.pi * 20 * 8, rel=0.03)
    palm = math.pi * 0.8 * 20 * 20
    hand = _area(_hand(u, v, a))
    assert 1.1 * palm < hand < 1.6 * palm, "four fingers stand out of the palm"
    above = (v < -1.1 * 20) & ((0.5 - _hand(u, v, a)).clamp(0, 1) > 0.5)
    columns = above.any(0).int()
    assert int((columns[1:] - columns[:-1]).clamp(min=0).sum()) + int(columns[0]) == 4, "four separate fingers"


def test_paste_is_seeded_leaves_its_input_and_respects_probability():
    images = torch.rand(64, 3, 32, 32)
    before = images.clone()
    first = DistractorPaster(torch.Generator().manual_seed(3))(images)
    again = DistractorPaster(torch.Generator().manual_seed(3))(images)
    other = DistractorPaster(torch.Generator().manual_seed(4))(images)
    assert torch.equal(images, before)
    assert torch.equal(first, again) and not torch.equal(first, other)
    changed = (first - images).abs().amax(1).gt(1e-6).flatten(1).float().mean(1)  # share per image
    hit = changed > 0
    assert 16 <= int(hit.sum()) <= 48, "about half the images get distractors"
    assert float(changed[hit].min()) > 0.002 and float(changed[hit].max()) < 0.9
    assert first.min() >= 0 and first.max() <= 1
    edges = (first - images).abs().amax(1)
    assert bool(((edges > 0.01) & (edges < 0.5 * edges.max())).any()), "soft edges"
    none = DistractorPaster(torch.Generator().manual_seed(3), probability=0.0)(images)
    assert torch.equal(none, images)
    every = DistractorPaster(torch.Generator().manual_seed(3), probability=1.0)(images)
    assert bool((every - images).abs().flatten(1).amax(1).gt(0).all())


@pytest.mark.parametrize(
    ("kwargs", "shape", "message"),
    [
        ({}, (4, 1, 8, 8), r"\[B, 3, H, W\]"),
        ({}, (3, 8, 8), r"\[B, 3, H, W\]"),
        ({"probability": 1.5}, (1, 3, 8, 8), "probability"),
        ({"max_count": 0}, (1, 3, 8, 8), "max_count"),
        ({"sizes": (0.3, 0.1)}, (1, 3, 8, 8), "sizes"),
    ],
)
def test_bad_arguments(kwargs, shape, message):
    with pytest.raises(ValueError, match=message):
        DistractorPaster(torch.Generator(), **kwargs)(torch.zeros(shape))


def test_train_inverse_with_distractors_records_it_and_changes_what_it_learns(tmp_path, tiny_arm4, failing_cli):
    common = ["train", "inverse", "--data", str(tiny_arm4), "--epochs", "1", "--batch-size", "16", "--device", "cpu"]
    assert main([*common, "-o", str(tmp_path / "plain")]) == 0
    assert main([*common, "--augment", "distractors", "-o", str(tmp_path / "aug")]) == 0
    plain = json.loads((tmp_path / "plain" / "config.json").read_text())
    aug = json.loads((tmp_path / "aug" / "config.json").read_text())
    assert plain["augment"] is None and aug["augment"] == "distractors"
    a = torch.load(tmp_path / "plain" / "weights.pt", weights_only=True)
    b = torch.load(tmp_path / "aug" / "weights.pt", weights_only=True)
    assert any(not torch.equal(a[key], b[key]) for key in a), "the same seed learnt from other images"
    code, err = failing_cli([*common, "--augment", "noise", "-o", str(tmp_path / "bad")])
    assert code == 2 and "--augment" in err and not (tmp_path / "bad").exists()


def test_uncertainty_leaves_the_estimate_as_it_trains_without_it(tmp_path, tiny_arm4):
    common = ["train", "inverse", "--data", str(tiny_arm4), "--epochs", "1", "--batch-size", "16", "--device", "cpu"]
    assert main([*common, "--augment", "distractors", "-o", str(tmp_path / "a")]) == 0
    assert main([*common, "--augment", "distractors", "--uncertainty", "-o", str(tmp_path / "u")]) == 0
    a = torch.load(tmp_path / "a" / "weights.pt", weights_only=True)
    u = torch.load(tmp_path / "u" / "weights.pt", weights_only=True)
    assert set(u) - set(a) and all(key.startswith("variance_head.") for key in set(u) - set(a))
    assert all(torch.equal(a[key], u[key]) for key in a), "the variance head changed what the estimate learnt"
