"""Models of one camera of a store of several: trained, evaluated, exported and tracked on that
camera's frames, and refused where two models saw through different cameras; and a model file of
both cameras, exported from the runs of each and tracked with both views fused, from the store
and from a video per camera."""

import json

import av
import cv2
import h5py
import numpy as np

from perceptcore import Tracker, data, load
from perceptcore.cli import main
from perceptcore.commands.figures import H264Writer
from perceptcore.data import sim
from perceptcore.data.footage import open_footage
from perceptcore.models import load_model


def test_a_run_learns_its_camera_and_reads_that_cameras_references(two_camera_ring):
    store, runs = two_camera_ring
    assert json.loads((runs["knn"] / "config.json").read_text())["camera"] == "cam1"
    assert json.loads((runs["deconv0"] / "config.json").read_text())["camera"] is None
    knn = load_model(runs["knn"]).model
    references = data.open(store, split="reference", camera="cam1")
    assert np.array_equal(np.asarray(knn.references.images), references.images(range(len(references))).numpy())


def test_the_model_file_and_the_tracker_see_through_the_runs_camera(two_camera_ring, tmp_path, capsys):
    store, runs = two_camera_ring
    model_file = tmp_path / "cam1.pcm"
    assert (
        main(["export", "--forward", str(runs["knn"]), "--inverse", str(runs["inverse"]), "-o", str(model_file)]) == 0
    )
    assert load(model_file).camera == "cam1"
    with h5py.File(model_file, "r") as f:
        assert json.loads(f.attrs["metadata"])["camera"] == "cam1"
    out = tmp_path / "track"
    assert main(["track", str(model_file), str(store), "--split", "test", "--no-video", "-o", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["source"]["camera"] == "cam1" and summary["frames"] == 32
    assert main(["eval", "inverse", str(runs["inverse"]), "--data", str(store), "-o", str(tmp_path / "e")]) == 0
    capsys.readouterr()


def test_models_of_different_cameras_are_refused_together(two_camera_ring, tmp_path, error_line):
    store, runs = two_camera_ring
    out = tmp_path / "mixed.pcm"
    assert main(["export", "--forward", str(runs["deconv0"]), "--inverse", str(runs["inverse"]), "-o", str(out)]) == 1
    assert "the runs learnt camera cam0 forward, camera cam1 inverse" in error_line()
    assert not out.exists()
    argv = ["eval", "forward", str(runs["knn"]), str(runs["deconv0"]), "--data", str(store), "-o", str(tmp_path / "f")]
    assert main(argv) == 1
    assert "the runs learnt different cameras" in error_line()
    argv = ["train", "inverse", "--data", str(store), "--camera", "cam7", "--epochs", "1", "-o", str(tmp_path / "r")]
    assert main(argv) == 1
    assert "has no camera 'cam7'; it has cam0, cam1" in error_line()


def test_a_model_file_of_both_cameras_holds_each_cameras_runs(two_camera_ring, two_cameras):
    store, runs = two_camera_ring
    path, printed = two_cameras
    model = load(path)
    assert list(model.views) == ["cam0", "cam1"] and model.format_version == 4
    assert model.forward_config.name == "DECONV" and model.view("cam1").forward_config.name.startswith("2-NN-FLOW")
    assert model.view("cam1").info["provenance"]["inverse"]["run"] == str(runs["inverse"].resolve())
    assert set(model.info["calibration"]["std_scale"]) == {"hybrid", "ekf", "inverse"}
    assert "camera cam0 pixel noise" in printed and "camera cam1 inverse model on val" in printed


def test_both_cameras_of_a_store_are_tracked_fused(two_camera_ring, two_cameras, tmp_path):
    store, _ = two_camera_ring
    out = tmp_path / "track"
    assert main(["track", str(two_cameras[0]), str(store), "--split", "test", "-o", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["source"]["camera"] == ["cam0", "cam1"] and summary["frames"] == 32
    cameras = summary["cameras"]
    assert list(cameras) == ["cam0", "cam1"] and all(c["frames"] == 32 for c in cameras.values())
    fused = np.array(list(summary["rmse_deg"].values()))
    for camera in cameras.values():
        assert len(camera["inverse_rmse_deg"]) == 4 and np.all(np.isfinite(camera["inverse_rmse_deg"]))
    assert np.all(np.isfinite(fused))
    with av.open(str(out / "overlay.mp4")) as video:  # a row of tiles per camera
        stream = video.streams.video[0]
        assert (stream.codec_context.height, stream.codec_context.width) == (2 * 6 * 32, 3 * 6 * 32)


def test_a_video_per_camera_is_tracked_as_the_store_is(two_camera_ring, two_cameras, tmp_path):
    store, _ = two_camera_ring
    test = {name: data.open(store, split="test", camera=name) for name in ("cam0", "cam1")}
    videos = {}
    for name, split in test.items():
        videos[name] = tmp_path / f"{name}.mp4"
        with H264Writer(videos[name], 30.0, crf=0) as writer:
            for frame in split.images(range(len(split))).numpy():
                writer.write(frame)
    out = tmp_path / "videos"
    argv = ["track", str(two_cameras[0]), "--source", f"cam1={videos['cam1']}", "--source", f"cam0={videos['cam0']}"]
    assert main([*argv, "--method", "inverse", "--no-video", "-o", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["source"]["kind"] == "cameras" and list(summary["source"]["sources"]) == ["cam1", "cam0"]
    assert summary["frames"] == 32 and all(c["frames"] == 32 for c in summary["cameras"].values())
    estimates = np.loadtxt(out / "estimates.csv", delimiter=",", skiprows=1)
    decoded = {name: [frame.image for frame in open_footage(path)] for name, path in videos.items()}
    tracker = Tracker(str(two_cameras[0]), "inverse")
    steps = [tracker.update({"cam0": a, "cam1": b}).x for a, b in zip(decoded["cam0"], decoded["cam1"])]
    assert np.allclose(estimates[:, 2:6], np.stack(steps), atol=1e-9)


def test_sources_the_model_file_lacks_or_whose_clocks_or_frame_sizes_do_not_fit_are_refused(
    two_camera_ring, two_cameras, tmp_path, write_image_bag, failing_cli, leftovers
):
    store, _ = two_camera_ring
    frames = data.open(store, split="test").images(range(8)).numpy()
    bag = tmp_path / "cam0.mcap"
    write_image_bag(bag, frames)
    out = tmp_path / "out"
    code, line = failing_cli(["track", str(two_cameras[0]), "--source", f"cam7={bag}:/camera/color", "-o", str(out)])
    assert code == 1 and "--source names camera cam7, which the model file lacks; its cameras: cam0, cam1" in line
    late = tmp_path / "late"  # an image folder's clock starts at 0 s, the bag's at 100 s
    late.mkdir()
    for i, frame in enumerate(frames):
        cv2.imwrite(str(late / f"{i}.png"), frame[..., ::-1])
    argv = ["track", str(two_cameras[0]), "--source", f"cam0={bag}:/camera/color", "--source", f"cam1={late}"]
    code, line = failing_cli([*argv, "-o", str(out)])
    assert code == 1 and "the clocks of source cam1" in line and "do not overlap" in line
    assert leftovers(tmp_path) == ["cam0.mcap", "late"]
    model = load(two_cameras[0])
    model.view("cam1").info["frame_size"] = [480, 640]  # as if cam1's store was imported from 640x480 frames
    resized = model.save(tmp_path / "imported.pcm")
    argv = ["track", str(resized), "--source", f"cam0={late}", "--source", f"cam1={late}", "--no-video"]
    code, line = failing_cli([*argv, "-o", str(out)])
    assert code == 1 and "camera cam1's model gives 32x32 frames, but the model learnt from 640x480 frames" in line
    assert "give --crop X,Y,W,H" in line and not out.exists()
    assert main([*argv, "--crop", "0,0,32,32", "-o", str(out)]) == 0


def test_a_calibration_store_calibrates_what_another_store_trained(two_camera_ring, tmp_path):
    store, runs = two_camera_ring
    other = sim.generate(
        tmp_path / "other.h5", mode="smooth", trajectories=1, frames=40, image_size=32, cameras=2, seed=9,
        splits="val=1", progress=False,
    )  # fmt: skip
    own, calibrated = tmp_path / "own.pcm", tmp_path / "calibrated.pcm"
    assert main(["export", "--inverse", str(runs["inverse0"]), "-o", str(own)]) == 0
    assert main(["export", "--inverse", str(runs["inverse0"]), "--calibration", str(other), "-o", str(calibrated)]) == 0
    own, calibrated = load(own), load(calibrated)
    assert calibrated.info["provenance"]["inverse"]["calibration"] == str(other)
    assert "calibration" not in own.info["provenance"]["inverse"]
    rmse = [m.info["calibration"]["inverse_val_rmse_deg"] for m in (own, calibrated)]
    assert rmse[0] != rmse[1], "the other store's val frames"
    assert not np.array_equal(own.inverse_covariance, calibrated.inverse_covariance)
