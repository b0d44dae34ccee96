"""The model file and ``perceptcore track`` as a new user runs them: train tiny models, export one
file, delete the store and the runs, move the file, and track an unseen trajectory from a
letterboxed 640x480 MP4, a PNG folder and an image-only ROS 2 bag (MCAP), all written here."""

import csv
import json
import re
import shutil

import av
import cv2
import h5py
import numpy as np
import pytest
import torch

import perceptcore
from perceptcore.cli import main
from perceptcore.commands import track_videos
from perceptcore.commands.figures import H264Writer
from perceptcore.commands.track import TrackSettings, track_footage
from perceptcore.data.footage import Camera, VideoFile, natural_key
from perceptcore.models import KNNFlow
from perceptcore.settings import from_dict
from perceptcore.tracking import filters
from perceptcore.tracking.filters import ROBUST_PIXEL_DOF

FRAMES = 12


@pytest.fixture(scope="module")
def model_file(tmp_path_factory, tiny_arm4):
    """A model file exported from runs whose store and folders are then deleted."""
    work = tmp_path_factory.mktemp("training")
    store = work / "arm4.h5"
    shutil.copy(tiny_arm4, store)
    common = ["--data", str(store), "--device", "cpu", "--batch-size", "16"]
    assert (
        main(["train", "forward", "--model", "knnflow", "--k", "2", "--epochs", "1", *common, "-o", str(work / "fw")])
        == 0
    )
    assert main(["train", "inverse", "--epochs", "3", *common, "-o", str(work / "inv")]) == 0
    assert (
        main(["export", "--forward", str(work / "fw"), "--inverse", str(work / "inv"), "-o", str(work / "r.pcm")]) == 0
    )
    assert main(["export", "--inverse", str(work / "inv"), "-o", str(work / "inverse_only.pcm")]) == 0
    models = tmp_path_factory.mktemp("models")
    for name in ("r.pcm", "inverse_only.pcm"):
        shutil.move(work / name, models / name)
    shutil.rmtree(work)
    return models / "r.pcm"


@pytest.fixture(scope="module")
def unseen(tmp_path_factory):
    """An unseen smooth trajectory rendered at 128 px, letterboxed into 640x480 frames, and its
    true states."""
    from perceptcore.data import open as open_store
    from perceptcore.data import sim

    folder = tmp_path_factory.mktemp("unseen")
    path = sim.generate(
        folder / "smooth.h5",
        scene="arm4",
        mode="smooth",
        trajectories=1,
        frames=FRAMES,
        image_size=128,
        seed=11,
        progress=False,
        splits="test=1.0",
        max_speed=60,
    )
    store = open_store(path)
    frames = np.zeros((FRAMES, 480, 640, 3), np.uint8)
    for canvas, image in zip(frames, store.images(range(FRAMES)).numpy()):
        canvas[:, 80:560] = cv2.resize(image, (480, 480), interpolation=cv2.INTER_LINEAR)
    return {"frames": frames, "truth": store.states.double().numpy(), "names": store.joint_names, "store": path}


def write_truth(path, key, values, truth, names):
    with open(path, "w", newline="") as f:
        rows = csv.writer(f)
        rows.writerow([key, *names])
        for value, state in zip(values, truth):
            rows.writerow([value, *state])
    return path


def read_estimates(out, names):
    with open(out / "estimates.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["frame", "time", *names, *(f"{n}_std" for n in names)]
    table = np.array(rows[1:], np.float64)
    return table


def check_outputs(out, names, frames):
    table = read_estimates(out, names)
    n = len(names)
    assert len(table) == frames and table[:, 0].tolist() == list(range(frames))
    std = table[:, 2 + n :]
    assert np.isfinite(table).all() and (std > 0).all()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == frames and summary["fps"] > 0
    plot = cv2.imread(str(out / "tracking.png"))
    assert plot is not None and plot.shape[0] > 300 and plot.std() > 10
    return table, summary


def test_model_file_round_trip(model_file):
    model = perceptcore.load(model_file)
    assert isinstance(model, perceptcore.PerceptModel) and model.format_version == 3
    assert model.dof == 4 and model.image_size == (32, 32) and len(model.joint_names) == 4
    assert model.forward.k == 2 and len(model.forward.references) == 64  # the reference split travels in the file
    assert model.pixel_noise.rank > 0 and model.pixel_noise.sigma2 > 0 and model.gamma > 0
    assert model.inverse_covariance.shape == (4, 4) and bool(
        (torch.linalg.eigvalsh(model.inverse_covariance) > 0).all()
    )
    assert (model.joint_low < model.joint_high).all()
    states = torch.from_numpy(np.stack([model.joint_low, model.joint_high])).float() * 0.5
    again = perceptcore.load(model_file)
    assert torch.equal(model.forward.predict(states), again.forward.predict(states))
    with h5py.File(model_file) as f:  # arrays and JSON only
        assert f.attrs["format"] == "perceptcore-model"
        assert json.loads(f["forward"].attrs["config"])["model"] == "knnflow"
        kinds = set()
        f.visititems(lambda name, obj: kinds.add(obj.dtype.kind) if isinstance(obj, h5py.Dataset) else None)
        assert kinds <= {"f", "i", "u"}


def test_references_paged_from_the_file_render_track_and_save_as_held_ones(tmp_path, model_file, unseen):
    held, paged = perceptcore.load(model_file), perceptcore.load(model_file, frame_memory="0")
    references = paged.forward.references
    assert references.paged and not held.forward.references.paged
    assert torch.equal(references.images[5], held.forward.references.images[5])
    with pytest.raises(IndexError, match="within the 64 frames"):
        references.images[torch.tensor([3, 64])]
    states = torch.from_numpy(np.linspace(paged.joint_low, paged.joint_high, 5)).float()
    assert torch.equal(held.forward.predict(states), paged.forward.predict(states))
    for method in ("hybrid", "ekf"):
        a, b = perceptcore.Tracker(held, method=method), perceptcore.Tracker(paged, method=method)
        for frame in unseen["frames"][:4]:
            np.testing.assert_array_equal(a.update(frame).x, b.update(frame).x)
    again = paged.save(tmp_path / "again.pcm")  # written a run of frames at a time
    with h5py.File(model_file) as f, h5py.File(again) as g:
        name = "forward/references/images"
        assert np.array_equal(f[name][()], g[name][()]) and g[name].chunks == f[name].chunks


def test_track_video_folder_and_bag_without_the_store(tmp_path, model_file, unseen, write_image_bag, capsys):
    names, truth = unseen["names"], unseen["truth"]
    video = tmp_path / "unseen.mp4"
    with H264Writer(video, 30.0) as writer:
        for frame in unseen["frames"]:
            writer.write(frame)
    frames_truth = write_truth(tmp_path / "truth_frames.csv", "frame", range(FRAMES), truth, names)
    assert main(["track", str(model_file), str(video), "--truth", str(frames_truth), "-o", str(tmp_path / "v")]) == 0
    table, summary = check_outputs(tmp_path / "v", names, FRAMES)
    np.testing.assert_allclose(table[:, 1], np.arange(FRAMES) / 30.0, atol=1e-6)  # the container's time stamps
    assert summary["method"] == "hybrid" and summary["source"]["kind"] == "video"
    assert from_dict(TrackSettings, summary["settings"], "summary.json") == TrackSettings(truth=str(frames_truth))
    assert summary["crop"] == {
        "x": 80,
        "y": 0,
        "w": 480,
        "h": 480,
        "frame_width": 640,
        "frame_height": 480,
        "given": False,
        "model_size": [32, 32],
    }
    assert summary["truth_frames"] == FRAMES and np.isfinite(summary["rmse_mean_deg"])
    assert "RMSE" in capsys.readouterr().out
    overlay = cv2.VideoCapture(str(tmp_path / "v" / "overlay.mp4"))
    ok, first = overlay.read()
    assert ok and first.shape == (6 * 32, 3 * 6 * 32, 3), "observed | predicted | residual, scaled to 192 px"
    assert int(overlay.get(cv2.CAP_PROP_FRAME_COUNT)) == FRAMES

    folder = tmp_path / "pngs"
    folder.mkdir()
    for k, frame in enumerate(unseen["frames"]):  # named so that only a natural sort orders them
        cv2.imwrite(str(folder / f"frame{k}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    assert (
        main(
            [
                "track",
                str(model_file),
                str(folder),
                "--fps",
                "10",
                "--method",
                "inverse",
                "--truth",
                str(frames_truth),
                "--no-video",
                "-o",
                str(tmp_path / "f"),
            ]
        )
        == 0
    )
    table, summary = check_outputs(tmp_path / "f", names, FRAMES)
    np.testing.assert_allclose(table[:, 1], np.arange(FRAMES) / 10.0)
    assert summary["overlay"].startswith("not written") and not (tmp_path / "f" / "overlay.mp4").exists()
    inverse = perceptcore.load(model_file).inverse
    crops = np.stack([cv2.resize(f[:, 80:560], (32, 32), interpolation=cv2.INTER_AREA) for f in unseen["frames"]])
    np.testing.assert_allclose(table[:, 2:6], inverse.predict(torch.from_numpy(crops)).double().numpy(), atol=1e-5)

    bag = tmp_path / "unseen_bag"
    stamps = write_image_bag(bag, unseen["frames"])
    time_truth = write_truth(tmp_path / "truth_times.csv", "time", stamps, truth, names)
    assert (
        main(
            [
                "track",
                str(model_file),
                str(bag),
                "--image-topic",
                "/camera/color",
                "--method",
                "ekf",
                "--truth",
                str(time_truth),
                "-o",
                str(tmp_path / "b"),
            ]
        )
        == 0
    )
    table, summary = check_outputs(tmp_path / "b", names, FRAMES)
    np.testing.assert_allclose(table[:, 1], stamps, atol=1e-6)
    assert summary["source"] == {"kind": "rosbag", "path": str(bag), "image_topic": "/camera/color"}
    assert summary["truth_frames"] == FRAMES and len(summary["rmse_deg"]) == 4

    mcap = next(bag.glob("*.mcap"))  # the storage file alone is a bag too
    assert (
        main(
            [
                "track",
                str(model_file),
                str(mcap),
                "--image-topic",
                "/camera/color",
                "--no-video",
                "-o",
                str(tmp_path / "m"),
            ]
        )
        == 0
    )
    np.testing.assert_allclose(read_estimates(tmp_path / "m", names)[:, 1], stamps, atol=1e-6)


def test_track_a_store_reports_the_truth_and_restarts_per_trajectory(tmp_path, model_file):
    from perceptcore.data import sim

    store = sim.generate(
        tmp_path / "two.h5",
        scene="arm4",
        mode="smooth",
        trajectories=2,
        frames=5,
        image_size=32,
        seed=3,
        progress=False,
        splits="test=1.0",
    )
    out = tmp_path / "s"
    assert main(["track", str(model_file), str(store), "--split", "test", "--no-video", "-o", str(out)]) == 0
    names = perceptcore.load(model_file).joint_names
    table, summary = check_outputs(out, names, 10)
    assert summary["truth"] == "store" and summary["truth_frames"] == 10
    assert table[5, 6] == pytest.approx(table[0, 6], rel=0.5), (
        "the second trajectory starts with the inverse model's std"
    )
    assert main(["track", str(model_file), str(store), "--trajectory", "1", "--no-video", "-o", str(out)]) == 0, (
        "an earlier track output is replaced"
    )
    assert len(read_estimates(out, names)) == 5


def test_tracker_streams_and_restarts_when_it_loses_the_robot(model_file, unseen):
    model = perceptcore.load(model_file)
    model.inverse_covariance = torch.eye(4, dtype=torch.float64) * np.radians(0.5) ** 2  # a confident inverse model
    tracker = perceptcore.Tracker(model, method="ekf", gate_frames=2)
    first, last = unseen["frames"][0], unseen["frames"][-1]
    estimates = [tracker.update(first, time=k / 30) for k in range(4)]
    assert all(e.std.shape == (4,) and (e.std > 0).all() and e.P.shape == (4, 4) for e in estimates)
    assert tracker.x.shape == (4,) and tracker.P.shape == (4, 4) and tracker.reinitialisations == []
    jumped = [tracker.update(last) for _ in range(4)]
    z = model.inverse.predict(torch.from_numpy(tracker.image).unsqueeze(0))[0].double().numpy()
    if np.abs(z - estimates[-1].x).max() > np.radians(5):  # the two frames look different to the inverse model
        assert tracker.reinitialisations and any(e.reinitialised for e in jumped)
    tracker.reset()
    assert tracker.x is None
    restarted = tracker.update(first)
    assert restarted.frame == 8 and not restarted.reinitialised
    fresh = perceptcore.Tracker(model, method="ekf").update(first)
    np.testing.assert_allclose(restarted.x, fresh.x)  # nothing of the old track is left
    np.testing.assert_allclose(restarted.P, fresh.P)


@pytest.mark.parametrize("robust", [None, True])
def test_the_tracker_steps_its_filter_as_driving_the_filter_by_hand_does(model_file, unseen, robust):
    """The Tracker adds the crop, the gate and the calibrated std to the filters of tracking/:
    the hybrid HybridTracker fed each frame's inverse estimate and covariance from the model
    file, the EKF ForwardEKF started from the first, give its estimates; ``robust=True`` is
    the tuned Student-t."""
    from perceptcore.tracking import ForwardEKF, HybridTracker

    model = perceptcore.load(model_file)
    for method in ("hybrid", "ekf"):
        tracker = perceptcore.Tracker(model, method=method, robust=robust)
        assert tracker.robust == (ROBUST_PIXEL_DOF if robust else None)
        frames = [tracker.prepare(frame) for frame in unseen["frames"][:6]]
        z, R = zip(*(model.inverse_estimates(torch.from_numpy(frame).unsqueeze(0)) for frame in frames))
        z, R = torch.cat(z), torch.cat(R)
        settings = dict(
            gamma=tracker.gamma, bounds=model.bounds, robust=robust, outlier_noise=tracker._fitted_noise(model)
        )
        if method == "hybrid":
            by_hand = HybridTracker(
                model.inverse, model.forward, model.pixel_noise, model.inverse_covariance, **settings
            )
        else:
            by_hand = ForwardEKF(model.forward, model.pixel_noise, z[0], R[0], coast_hidden=False, **settings)
        for k, frame in enumerate(frames):
            estimate = tracker.update(frame)
            if k:
                by_hand.predict()
            by_hand.update(frame, (z[k], R[k])) if method == "hybrid" else by_hand.update(frame)
            assert not estimate.reinitialised
            np.testing.assert_allclose(estimate.x, by_hand.x.numpy(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(tracker.P, by_hand.P.numpy() * np.outer(tracker.std_scale, tracker.std_scale))


def test_inverse_only_model_file(tmp_path, model_file, unseen, error_line):
    inverse_only = model_file.with_name("inverse_only.pcm")
    model = perceptcore.load(inverse_only)
    assert model.forward is None and model.inverse is not None
    with pytest.raises(ValueError, match="needs a forward model"):
        perceptcore.Tracker(model)
    estimate = perceptcore.Tracker(model, method="inverse").update(unseen["frames"][0])
    np.testing.assert_allclose(estimate.P, model.inverse_covariance.numpy())
    assert main(["track", str(inverse_only), str(unseen["store"]), "-o", str(tmp_path / "o")]) == 1
    assert "use --method inverse" in error_line()


def test_an_inverse_cnn_with_its_variance_gives_each_frame_its_own_covariance(tmp_path, tiny_arm4, unseen):
    from perceptcore.data import open as open_store

    common = ["--data", str(tiny_arm4), "--device", "cpu", "--batch-size", "16"]
    run, path = tmp_path / "inv", tmp_path / "u.pcm"
    assert (
        main(
            ["train", "inverse", "--epochs", "2", "--uncertainty", "--augment", "distractors", *common, "-o", str(run)]
        )
        == 0
    )
    assert main(["export", "--inverse", str(run), "-o", str(path)]) == 0
    model = perceptcore.load(path)
    assert model.inverse.config.variance and "with its error variance" in model.describe()
    C = model.inverse_standardised_covariance
    assert C.shape == (4, 4) and model.info["calibration"]["inverse_standardised_std"] == pytest.approx(
        C.diagonal().sqrt().tolist()
    )
    # Calibrated on val: the errors' NIS under each frame's covariance averages the joint count.
    val = open_store(tiny_arm4, split="val")
    z, R = model.inverse_estimates(val.images(range(len(val))))
    errors = z - val.states.double()
    nis = torch.einsum("ti,tij,tj->t", errors, torch.linalg.inv(R), errors)
    assert float(nis.mean()) == pytest.approx(4.0, rel=1e-3)
    assert not torch.allclose(R, R[:1].expand_as(R), rtol=1e-4, atol=0), "every frame the same covariance"
    assert (torch.linalg.eigvalsh(R) > 0).all()
    out = tmp_path / "o"
    assert main(["track", str(path), str(unseen["store"]), "--method", "inverse", "--no-video", "-o", str(out)]) == 0
    table = read_estimates(out, model.joint_names)
    prepare = perceptcore.Tracker(model, method="inverse").prepare
    seen = np.stack([prepare(image) for image in open_store(unseen["store"]).images(range(FRAMES)).numpy()])
    expected = model.inverse_estimates(seen)[1]
    np.testing.assert_allclose(table[:, 6:], expected.diagonal(dim1=1, dim2=2).sqrt().numpy(), rtol=1e-5)

    def rebuilt(**parts):
        return perceptcore.PerceptModel(
            model.joint_names,
            model.image_size,
            model.joint_low,
            model.joint_high,
            inverse=model.inverse,
            inverse_config=model.inverse_config,
            inverse_covariance=model.inverse_covariance,
            **parts,
        )

    with pytest.raises(ValueError, match="standardised covariance"):
        rebuilt()
    with pytest.raises(ValueError, match="inverse_standardised_covariance must be a finite 4 x 4"):
        rebuilt(inverse_standardised_covariance=torch.full((4, 4), float("nan")))


def test_live_camera_writes_as_it_goes(tmp_path, model_file, unseen):
    class FileCamera(Camera):  # the OpenCV capture API on a file: no camera device here
        def __init__(self, path):
            self.name, self.index, self.capture = "camera 0", 0, cv2.VideoCapture(str(path))

    video = tmp_path / "cam.mp4"
    with H264Writer(video, 30.0) as writer:
        for frame in unseen["frames"]:
            writer.write(frame)
    summary = track_footage(model_file, FileCamera(video), tmp_path / "live", max_frames=5, progress=False)
    assert summary["source"] == {"kind": "camera", "device": 0} and summary["frames"] == 5
    table = read_estimates(tmp_path / "live", perceptcore.load(model_file).joint_names)
    assert table[:, 0].tolist() == [0, 1, 2, 3, 4] and (np.diff(table[:, 1]) >= 0).all()


def test_the_overlay_keeps_its_frames_in_order_through_the_worker(tmp_path, model_file, monkeypatch):
    monkeypatch.setattr(track_videos, "OVERLAY_BATCH", 3)  # 10 frames: four batches queue behind each other
    model = perceptcore.load(model_file)
    overlay = track_videos.Overlay(tmp_path / "overlay.mp4", model)
    levels = np.arange(10) * 25
    for level in levels:
        overlay.add({model.camera: np.full((32, 32, 3), level, np.uint8)}, np.zeros(4), level / 250)
    overlay.close()
    with av.open(str(tmp_path / "overlay.mp4")) as video:
        stream = video.streams.video[0]
        observed = [frame.to_ndarray(format="rgb24")[:, :192].mean() for frame in video.decode(stream)]
        assert float(stream.average_rate) == pytest.approx(10.0)  # from the first batch's times
    np.testing.assert_allclose(observed, levels, atol=3)


def test_an_error_on_the_overlays_worker_fails_the_run_and_leaves_nothing(tmp_path, model_file, unseen, monkeypatch):
    def fail(self, states, batch_size=64):
        raise RuntimeError("the overlay's render failed")

    video = tmp_path / "in.mp4"
    with H264Writer(video, 30.0) as writer:
        for frame in unseen["frames"]:
            writer.write(frame)
    monkeypatch.setattr(KNNFlow, "predict", fail)
    with pytest.raises(RuntimeError, match="the overlay's render failed"):
        track_footage(model_file, VideoFile(video), tmp_path / "out", progress=False)
    assert [path.name for path in tmp_path.iterdir()] == ["in.mp4"]


def test_natural_sort():
    assert sorted(["f10.png", "f2.png", "F1.png"], key=natural_key) == ["F1.png", "f2.png", "f10.png"]


@pytest.fixture
def bad_inputs(tmp_path, model_file, unseen, write_image_bag):
    empty = tmp_path / "empty"
    empty.mkdir()
    not_model = tmp_path / "not_model.pcm"
    not_model.write_bytes(b"\x00" * 100)
    newer = tmp_path / "newer.pcm"
    shutil.copy(model_file, newer)
    with h5py.File(newer, "a") as f:
        f.attrs["format_version"] = 99
    video = tmp_path / "v.mp4"
    with H264Writer(video, 30.0) as writer:
        for frame in unseen["frames"][:2]:
            writer.write(frame)
    bag = tmp_path / "bag"
    write_image_bag(bag, unseen["frames"][:2])
    text = tmp_path / "notes.txt"
    text.write_text("not a video")
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    broken = tmp_path / "broken"
    broken.mkdir()
    shutil.copy(bad, broken / "0.png")
    return {
        "model": model_file,
        "empty": empty,
        "not_model": not_model,
        "newer": newer,
        "video": video,
        "bag": bag,
        "text": text,
        "broken": broken,
        "store": unseen["store"],
        "tmp": tmp_path,
    }


@pytest.mark.parametrize(
    "args, message",
    [
        (["track", "{model}", "{tmp}/missing.mp4", "-o", "{tmp}/o"], "source .*missing.mp4' does not exist"),
        (["track", "{tmp}/missing.pcm", "{video}", "-o", "{tmp}/o"], "model file .*missing.pcm' does not exist"),
        (["track", "{not_model}", "{video}", "-o", "{tmp}/o"], "not_model.pcm' is not a perceptcore model file"),
        (["track", "{video}", "{video}", "-o", "{tmp}/o"], "v.mp4' is not a perceptcore model file"),
        (["track", "{newer}", "{video}", "-o", "{tmp}/o"], "has format version 99, newer than"),
        (
            ["track", "{model}", "{bag}", "--image-topic", "/nope", "-o", "{tmp}/o"],
            "has no topic '/nope'; its image topics: /camera/color",
        ),
        (["track", "{model}", "{bag}", "-o", "{tmp}/o"], "needs --image-topic; its image topics: /camera/color"),
        (
            ["track", "{model}", "{video}", "--crop", "600,0,100,100", "-o", "{tmp}/o"],
            r"crop 600,0,100,100 .* does not lie inside the 640x480 frame",
        ),
        (["track", "{model}", "{video}", "--crop", "1,2,3", "-o", "{tmp}/o"], "must be x,y,w,h"),
        (["track", "{model}", "{empty}", "-o", "{tmp}/o"], "empty' has no PNG or JPEG image"),
        (["track", "{model}", "{broken}", "-o", "{tmp}/o"], "0.png' cannot be decoded"),
        (["track", "{model}", "{text}", "-o", "{tmp}/o"], "notes.txt' is not a video that PyAV can decode"),
        (["track", "{model}", "{store}", "--trajectory", "7", "-o", "{tmp}/o"], "has no trajectory 7"),
        (["track", "{model}", "{video}", "--truth", "{text}", "-o", "{tmp}/o"], "needs a 'frame' or a 'time' column"),
        (["track", "{model}", "{video}", "--truth", "{video}", "-o", "{tmp}/o"], "v.mp4' is not UTF-8 text"),
        (["track", "{model}", "{video}", "--fps", "nan", "-o", "{tmp}/o"], "not a finite number"),
        (
            ["track", "{model}", "{video}", "--robust", "--method", "inverse", "-o", "{tmp}/o"],
            "use --method hybrid or ekf",
        ),
        (["track", "{model}", "-o", "{tmp}/o"], "give a SOURCE"),
        (["track", "{model}", "--camera", "97", "-o", "{tmp}/o"], "camera 97 cannot be opened"),
        (["track", "{model}", "{video}", "-o", "{empty}/../notes.txt"], "exists and is not a folder"),
        (["export", "-o", "{tmp}/x.pcm"], "give --forward RUN, --inverse RUN or both"),
        (["export", "--inverse", "{tmp}/nothing", "-o", "{tmp}/x.pcm"], "is not a run folder"),
    ],
)
def test_bad_input(bad_inputs, failing_cli, args, message):
    tmp = bad_inputs["tmp"]
    before = sorted(p.name for p in tmp.iterdir())
    code, err = failing_cli([a.format(**bad_inputs) for a in args])
    assert re.search(message, err), err
    assert code in (1, 2)
    assert sorted(p.name for p in tmp.iterdir()) == before, "nothing is left behind"


def test_robust_tracking_writes_the_outlier_video(tmp_path, model_file, tiny_arm4):
    import av

    out = tmp_path / "robust"
    assert (
        main(
            [
                "track",
                str(model_file),
                str(tiny_arm4),
                "--split",
                "test",
                "--robust",
                "--max-frames",
                "12",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outliers"] == "outliers.mp4" and summary["settings"]["robust"] is True
    with av.open(str(out / "outliers.mp4")) as container:
        stream = container.streams.video[0]
        frames = [frame.to_ndarray(format="rgb24") for frame in container.decode(stream)]
    assert len(frames) == 12 and frames[0].shape == (192, 3 * 192, 3), "frame, tinted frame, weights; 32 px x 6"
    weights = np.stack([f[:, 2 * 192 :].mean(2) for f in frames]) / 255
    assert 0.05 < weights.mean() < 1.0 and weights.min() < 0.5, "the weights vary and some pixels are weighed down"


def _pull_of_a_pushed_estimate(model_file, unseen, robust, sds, frame):
    """(how far a hybrid's estimate of ``frame`` moves when its inverse estimate of that frame
    is pushed ``sds`` of its standard deviations off on every joint, after the first six unseen
    frames; the estimate; the tracker)."""
    model = perceptcore.load(model_file)
    push = sds * model.inverse_covariance.diagonal().sqrt().float()
    tracker, twin = (perceptcore.Tracker(model, method="hybrid", robust=robust) for _ in range(2))
    for previous in unseen["frames"][:6]:
        tracker.update(previous)
        twin.update(previous)
    honest = twin.update(frame).x
    fooled = model.inverse.predict
    model.inverse.predict = lambda images: fooled(images) + push
    estimate = tracker.update(frame)
    return float(np.abs(estimate.x - honest).max()), estimate, tracker


def test_a_robust_hybrid_takes_little_from_an_inverse_estimate_far_from_what_the_image_shows(model_file, unseen):
    """One frame's inverse estimate is pushed eight of its standard deviations off on every
    joint: the Gaussian hybrid follows it by its fixed gain, the robust one, which takes it
    after the image, widens that measurement's noise by its NIS against the image's posterior."""
    pulls = {}
    for robust in (None, ROBUST_PIXEL_DOF):
        pulls[robust], estimate, _ = _pull_of_a_pushed_estimate(model_file, unseen, robust, 8, unseen["frames"][6])
        assert not estimate.reinitialised
    assert 0 < pulls[ROBUST_PIXEL_DOF] < 0.5 * pulls[None], pulls


def test_a_robust_hybrid_takes_less_from_the_inverse_cnn_where_a_box_hides_the_robot(model_file, unseen, monkeypatch):
    """A box over the robot, and an inverse estimate pushed four of its standard deviations off:
    the image update keeps less than all of some joint's image information, and widening the
    inverse noise by that share (``ROBUST_INVERSE_POWER``) leaves the pushed estimate less pull
    than the Student-t on its NIS alone."""
    boxed = unseen["frames"][6].copy()
    boxed[120:360, 200:440] = (230, 40, 200)
    pulls, kept = {}, None
    for power in (0.0, filters.ROBUST_INVERSE_POWER):
        monkeypatch.setattr(filters, "ROBUST_INVERSE_POWER", power)
        pulls[power], _, tracker = _pull_of_a_pushed_estimate(model_file, unseen, ROBUST_PIXEL_DOF, 4, boxed)
        kept = tracker.filter.kept
    assert kept.shape == (4,) and float(kept.min()) < 0.9 and float(kept.max()) <= 1.0, kept
    assert 0 < pulls[filters.ROBUST_INVERSE_POWER] < 0.8 * pulls[0.0], pulls


def test_export_scales_each_trackers_std_to_be_honest_on_the_val_trajectories(tmp_path):
    from perceptcore import Tracker
    from perceptcore.data import open as open_store
    from perceptcore.data import sim

    store = sim.generate(
        tmp_path / "smooth.h5",
        scene="arm4",
        mode="smooth",
        trajectories=8,
        frames=40,
        image_size=32,
        seed=3,
        progress=False,
        splits="reference=0.375,train=0.375,val=0.25",
        max_speed=40,
    )
    common = ["--data", str(store), "--device", "cpu", "--batch-size", "16"]
    assert main(["train", "forward", "--model", "knnflow", "--epochs", "1", *common, "-o", str(tmp_path / "fw")]) == 0
    assert main(["train", "inverse", "--epochs", "2", *common, "-o", str(tmp_path / "inv")]) == 0
    path = tmp_path / "r.pcm"
    assert main(["export", "--forward", str(tmp_path / "fw"), "--inverse", str(tmp_path / "inv"), "-o", str(path)]) == 0
    model = perceptcore.load(path)
    scales = model.info["calibration"]["std_scale"]
    assert set(scales) == {"hybrid", "inverse", "ekf"}
    val = open_store(store, split="val")
    for method, scale in scales.items():
        assert len(scale) == 4 and min(scale) > 0
        plain = perceptcore.load(path)
        del plain.info["calibration"]["std_scale"]
        inside, ratios = [], []
        for trajectory in np.unique(val.trajectory.numpy()):
            rows = np.flatnonzero(val.trajectory.numpy() == trajectory)
            scaled, unscaled = Tracker(model, method), Tracker(plain, method)
            for image, state in zip(val.images(rows).numpy(), val.states[rows].double().numpy()):
                a, b = scaled.update(image), unscaled.update(image)
                assert np.array_equal(a.x, b.x)
                ratios.append(a.std / b.std)
                inside.append(np.abs(a.x - state) <= 2 * a.std)
        assert np.allclose(ratios, scale)
        assert np.mean(inside, axis=0).min() >= 0.95  # 95.4% by construction, to the quantile's interpolation


def _videos(folder, unseen, names):
    """Short videos of the unseen trajectory at the given paths under ``folder``."""
    paths = []
    for k, name in enumerate(names):
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        with H264Writer(path, 30.0) as writer:
            for frame in unseen["frames"][k : k + 6]:
                writer.write(frame)
        paths.append(path)
    return paths


def test_several_recordings_each_into_its_folder_one_failing(tmp_path, model_file, unseen, failing_cli):
    a, b, c = _videos(tmp_path, unseen, ["a/run.mp4", "b/run.mp4", "c.mp4"])
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"\x00not a video" * 40)
    out = tmp_path / "out"
    code, err = failing_cli(
        ["track", str(model_file), str(a), str(b), str(broken), str(c), "--no-video", "-o", str(out)]
    )
    assert code == 1 and "1 of 4 recordings failed; the first, " in err and "broken.mp4" in err, err
    assert sorted(p.name for p in out.iterdir()) == ["c", "run", "run-2", "summary.csv", "summary.md"]
    with open(out / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["folder"], r["status"], r["frames"]) for r in rows] == [
        ("run", "tracked", "6"),
        ("run-2", "tracked", "6"),
        ("broken", "failed", ""),
        ("c", "tracked", "6"),
    ]
    assert "broken.mp4" in rows[2]["error"] and rows[2]["error"]
    # Each folder is what tracking that recording alone writes.
    assert main(["track", str(model_file), str(c), "--no-video", "-o", str(tmp_path / "alone")]) == 0
    np.testing.assert_array_equal(
        read_estimates(out / "c", unseen["names"]), read_estimates(tmp_path / "alone", unseen["names"])
    )


def test_patterns_lists_and_folders_name_the_recordings(tmp_path):
    from perceptcore.commands.track_batch import is_batch, recordings

    folder = tmp_path / "takes"
    folder.mkdir()
    for name in ("b.mp4", "a.mp4", "notes.txt"):
        (folder / name).write_bytes(b"")
    (tmp_path / "list.txt").write_text("# the takes\ntakes/b.mp4\n\ntakes/a.mp4\n")
    images = tmp_path / "pngs"
    images.mkdir()
    (images / "0.png").write_bytes(b"")
    both = [folder / "a.mp4", folder / "b.mp4"]
    assert recordings([str(folder / "*.mp4")]) == both
    assert recordings([str(folder)]) == both
    assert recordings([f"@{tmp_path / 'list.txt'}"]) == [tmp_path / "takes/b.mp4", tmp_path / "takes/a.mp4"]
    assert recordings([str(folder / "a.mp4"), str(folder / "*.mp4")]) == both, "each once"
    assert is_batch([str(folder)]) and is_batch(["x.mp4", "y.mp4"]) and is_batch(["runs/*.mp4"])
    assert not is_batch([str(images)]) and not is_batch([str(folder / "a.mp4")]), "an image folder is one recording"


def test_recordings_tracked_on_a_cluster_equal_one_after_the_other(tmp_path, model_file, unseen, scheduler, capsys):
    videos = _videos(tmp_path, unseen, ["one.mp4", "two.mp4"])
    common = ["--quiet", "track", str(model_file), *map(str, videos), "--no-video"]
    assert main([*common, "-o", str(tmp_path / "here")]) == 0
    assert main([*common, "--cluster", scheduler, "-o", str(tmp_path / "there")]) == 0
    out = capsys.readouterr().out
    assert "| one.mp4" not in out and f"{tmp_path}/one.mp4 | one | tracked | 6 |" in out
    assert "tracked 2 of 2 recordings" in out
    for name in ("one", "two"):
        np.testing.assert_allclose(
            read_estimates(tmp_path / "there" / name, unseen["names"]),
            read_estimates(tmp_path / "here" / name, unseen["names"]),
            atol=1e-5,
        )


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["{v}", "{v}", "--truth", "{v}"], "--truth is one recording.s"),
        (["{v}", "--cluster", "local"], "--cluster and --workers are for several recordings"),
        (["{v}", "{v}", "--workers", "2"], "--workers sizes a local cluster"),
        (["{tmp}/none/*.mp4"], "matches no recording"),
        (["@{tmp}/missing.txt"], "list of recordings .*missing.txt' does not exist"),
    ],
)
def test_bad_batches(tmp_path, model_file, failing_cli, args, message):
    video = tmp_path / "v.mp4"
    video.write_bytes(b"")
    filled = [a.format(v=video, tmp=tmp_path) for a in args]
    code, err = failing_cli(["track", str(model_file), *filled, "-o", str(tmp_path / "out")])
    assert code == 1 and re.search(message, err), err
    assert not (tmp_path / "out").exists()
