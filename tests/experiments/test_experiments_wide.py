"""Frames as cameras make them: a 4:3 store through every forward model, the inverse CNN, the
model file, the tracker and its outputs, and a 4:3 video imported at a 4:3 size."""

import csv
import json

import cv2
import numpy as np
import pytest
import torch

import perceptcore
from perceptcore import data
from perceptcore.cli import main
from perceptcore.commands.figures import H264Writer
from perceptcore.data.store import StoreWriter
from perceptcore.models import Deconv, KNNFlow, ReferenceSet, trunk_preset

SIZE = (24, 32)  # (height, width): 32x24
ROWS = slice(4, 28)  # the rows of tiny_arm4's 32 px frames the 4:3 store keeps
FRAMES = 10


@pytest.fixture(scope="module")
def wide(tmp_path_factory, tiny_arm4):
    """tiny_arm4 cut to 32x24, its splits kept."""
    src = data.open(tiny_arm4)
    path = tmp_path_factory.mktemp("wide") / "wide.h5"
    with StoreWriter(path, joint_names=src.joint_names, image_size=SIZE, robot="arm4", source={}, fps=30) as writer:
        writer.append(
            images=src.images(range(len(src))).numpy()[:, ROWS],
            states=src.states.numpy(),
            trajectory=src.trajectory.numpy(),
            time=src.time.numpy(),
        )
        return writer.close({name: data.open(tiny_arm4, split=name).indices.numpy() for name in src.splits})


@pytest.mark.parametrize("kind", ["knnflow2+paint", "deconv"])
def test_image_jacobian_on_wide_images_matches_jacfwd(wide, kind):
    refs = ReferenceSet.from_dataset(data.open(wide, split="reference"))
    trunk = trunk_preset("small", SIZE)
    if kind == "deconv":
        model = Deconv(4, trunk)
        model.normalizer.fit(refs.states)
        head = model.painter.trunk.head
    else:
        model = KNNFlow(4, 2, trunk, paint=True)
        model.set_references(refs)
        model.start_background(refs)
        head = model.branch.head
    torch.nn.init.normal_(head.weight, std=0.01)
    model = model.double().eval()
    x = refs.states[3].double() + 0.05
    image, jacobian = model.image_jacobian(x)
    with torch.no_grad():
        expected = torch.func.jacfwd(model.measurement_function(x))(x).permute(3, 0, 1, 2)
    assert image.shape == (3, *SIZE) and jacobian.shape == (4, 3, *SIZE)
    assert expected.abs().max() > 1e-4
    torch.testing.assert_close(jacobian, expected, atol=1e-12, rtol=1e-9)


def test_every_model_the_model_file_and_the_tracker_take_4_3_frames(tmp_path, wide, capsys):
    common = ["--data", str(wide), "--device", "cpu", "--batch-size", "16", "--epochs", "1"]
    runs = {
        "knn2": ["--model", "knnflow", "--k", "2"],
        "deconv": ["--model", "deconv"],
        "gan": ["--model", "gan"],
        "nn": ["--model", "nn"],
    }
    for name, args in runs.items():
        assert main(["train", "forward", *args, *common, "-o", str(tmp_path / name)]) == 0
    assert main(["train", "inverse", *common, "-o", str(tmp_path / "inv")]) == 0
    folders = [str(tmp_path / name) for name in runs]
    assert main(["eval", "forward", *folders, "--data", str(wide), "-o", str(tmp_path / "eval")]) == 0
    table = json.loads((tmp_path / "eval" / "table.json").read_text())
    assert len(table["rows"]) == 4 and all(np.isfinite(row["mean_l1"]) for row in table["rows"])
    grid = cv2.imread(str(tmp_path / "eval" / "grid.png"))
    assert grid.shape[1] > grid.shape[0], "rows of 4:3 tiles"
    pcm = tmp_path / "wide.pcm"
    assert main(["export", "--forward", folders[0], "--inverse", str(tmp_path / "inv"), "-o", str(pcm)]) == 0
    model = perceptcore.load(pcm)
    assert model.image_size == SIZE and "32x24" in model.describe()
    assert model.forward.predict(torch.from_numpy(model.joint_low).float()[None]).shape == (1, 3, *SIZE)

    # Footage at 128x96 (4:3): the tracker keeps the whole frame, as the store's frames were cut.
    store = data.open(wide, split="test")
    frames = [cv2.resize(im, (128, 96), interpolation=cv2.INTER_LINEAR) for im in store.images(range(FRAMES)).numpy()]
    video = tmp_path / "wide.mp4"
    with H264Writer(video, 30.0) as writer:
        for frame in frames:
            writer.write(frame)
    truth = tmp_path / "truth.csv"
    with open(truth, "w", newline="") as f:
        rows = csv.writer(f)
        rows.writerow(["frame", *store.joint_names])
        rows.writerows([k, *state] for k, state in enumerate(store.states[:FRAMES].tolist()))
    out = tmp_path / "track"
    assert main(["track", str(pcm), str(video), "--truth", str(truth), "-o", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["crop"]["w"] == 128 and summary["crop"]["h"] == 96 and summary["crop"]["model_size"] == [24, 32]
    assert summary["truth_frames"] == FRAMES and np.isfinite(summary["rmse_mean_deg"])
    overlay = cv2.VideoCapture(str(out / "overlay.mp4"))
    ok, first = overlay.read()
    assert ok and first.shape == (6 * 24, 3 * 6 * 32, 3), "observed | predicted | residual, 4:3 tiles 192 px wide"
    tracker = perceptcore.Tracker(model, method="ekf")
    estimate = tracker.update(frames[0])
    assert tracker.image.shape == (*SIZE, 3) and np.isfinite(estimate.x).all()
    with pytest.raises(ValueError, match=r"\[3, 24, 32\]"):
        tracker.filter.update(torch.zeros(3, 32, 32))


def test_a_4_3_video_imports_whole_at_a_4_3_size(tmp_path, capsys):
    frames = np.zeros((6, 96, 128, 3), np.uint8)
    frames[:, :, :16] = (255, 0, 0)  # a red band at the left edge, which a centred square would cut off
    video = tmp_path / "run.mp4"
    with H264Writer(video, 10.0) as writer:
        for frame in frames:
            writer.write(frame)
    log = tmp_path / "joints.csv"
    log.write_text("time,j\n" + "".join(f"{k / 10},{k * 0.1}\n" for k in range(6)))
    out = tmp_path / "run.h5"
    args = ["data", "import-video", str(video), "--csv", str(log), "--joints", "j", "--size", "32x24"]
    assert main([*args, "--splits", "train=1.0", "-o", str(out)]) == 0
    assert "32x24" in capsys.readouterr().out
    images = data.open(out).images(range(6)).numpy()
    assert images.shape == (6, 24, 32, 3) and images[:, :, :3, 0].mean() > 200, "the left edge is kept"
    assert main([*args[:-2], "--splits", "train=1.0", "-o", str(tmp_path / "default.h5")]) == 0
    assert data.open(tmp_path / "default.h5").image_size == (48, 64), "by default 64 wide at the camera's 4:3"
