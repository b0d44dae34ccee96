"""The video + CSV importer on a video that OpenCV writes here: frame k shows a grey level that
encodes k, and joint i moves as (i + 1) * t + 0.1 i on the CSV's clock."""

import re

import cv2
import numpy as np
import pytest

import perceptcore.data as data
from perceptcore.cli import main
from perceptcore.data.video import import_video

FPS = 10.0
JOINTS = ["a", "b"]


def level(k):
    return 20 + 10 * k


def write_video(path, frames=12, shape=(30, 40)):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (shape[1], shape[0]))
    assert writer.isOpened()
    for k in range(frames):
        writer.write(np.full((*shape, 3), level(k), np.uint8))
    writer.release()
    return path


def write_csv(path, times, *, columns=("time", "a", "b"), nan_row=None):
    rows = [",".join(columns)]
    for r, t in enumerate(times):
        values = [t, t + 0.0, 2 * t + 0.1]
        if nan_row == r:
            values[2] = float("nan")
        rows.append(",".join(repr(float(v)) for v in values[: len(columns)]))
    path.write_text("\n".join(rows) + "\n")
    return path


def test_import_pairs_frames_with_the_log(tmp_path):
    video = write_video(tmp_path / "v.avi")
    # Joints at 25 Hz from 0.5 s to 2.0 s; the video starts at 0.3 s, so frames 0 and 1 (0.3, 0.4 s)
    # come before the log and are dropped; the last frame, at 1.4 s, is inside.
    csv = write_csv(tmp_path / "j.csv", np.arange(0.5, 2.0, 0.04))
    out = import_video(video, csv, tmp_path / "o.h5", joints=JOINTS, image_size=8, video_start=0.3, progress=False)
    ds = data.open(out)
    times = 0.3 + np.arange(12) / FPS
    np.testing.assert_allclose(ds.time.numpy(), times[2:], atol=1e-9)
    np.testing.assert_allclose(ds.states.numpy(), np.stack([times[2:], 2 * times[2:] + 0.1], 1), atol=1e-5)
    grey = ds.images(range(len(ds))).numpy().reshape(len(ds), -1).mean(1)
    np.testing.assert_allclose(grey, [level(k) for k in range(2, 12)], atol=3)  # MJPG is lossy
    assert ds.trajectory.unique().tolist() == [0] and abs(ds.fps - FPS) < 1e-6


def test_several_videos_are_one_store_with_a_camera_each(tmp_path, capsys):
    front = write_video(tmp_path / "front.avi")  # 12 frames at 10 frames/s: the rows
    side = tmp_path / "side.avi"  # 16 frames at 20 frames/s, half as bright: it ends at 0.75 s
    writer = cv2.VideoWriter(str(side), cv2.VideoWriter_fourcc(*"MJPG"), 2 * FPS, (20, 30))
    for k in range(16):
        writer.write(np.full((30, 20, 3), level(k) // 2, np.uint8))
    writer.release()
    csv = write_csv(tmp_path / "j.csv", np.arange(0.0, 2.0, 0.04))
    argv = ["data", "import-video", str(front), str(side), "--csv", str(csv), "--joints", "a,b", "--size", "16"]
    assert main([*argv, "-o", str(tmp_path / "o.h5")]) == 0
    assert "camera side" in capsys.readouterr().out
    rows, other = data.open(tmp_path / "o.h5", camera="front"), data.open(tmp_path / "o.h5", camera="side")
    assert rows.cameras == ["front", "side"] and np.array_equal(rows.time, other.time)
    assert rows.camera_attrs["source_frame_size"].tolist() == [30, 40]
    assert other.camera_attrs["source_frame_size"].tolist() == [30, 20]
    # Rows after 0.775 s have no side frame within half of its interval: they are dropped.
    np.testing.assert_allclose(rows.time.numpy(), np.arange(8) / FPS, atol=1e-9)
    grey = other.images(range(len(other))).numpy().reshape(len(other), -1).mean(1)
    np.testing.assert_allclose(grey, [level(2 * k) // 2 for k in range(8)], atol=3)  # the frame at each row's time
    with pytest.raises(ValueError, match="name their cameras by file name, which must differ"):
        import_video([front, front], csv, tmp_path / "x.h5", joints=JOINTS, progress=False)


def _cli(tmp_path, video, csv, *extra):
    return main(
        [
            "data",
            "import-video",
            str(video),
            "--csv",
            str(csv),
            "--joints",
            "a,b",
            "--size",
            "8",
            "-o",
            str(tmp_path / "o.h5"),
            *extra,
        ]
    )


@pytest.mark.parametrize(
    "csv_kw, extra, message",
    [
        (dict(columns=("t", "a", "b")), [], "has no column 'time'; its columns: t, a, b"),
        (dict(), ["--joints", "a,c"], "has no column 'c'"),
        (dict(nan_row=4), [], r"line 6: b is NaN"),
        (dict(times=[0.0, 0.5, 0.5, 1.0]), [], r"line 4: times in 'time' must increase"),
        (dict(times=np.arange(50.0, 51.0, 0.1)), [], "no frame of .* lies within --max-gap"),
        (dict(), ["--time-column", "a", "--joints", "b", "--max-gap", "-1"], "--max-gap"),
    ],
)
def test_bad_csv(tmp_path, error_line, csv_kw, extra, message, leftovers):
    video = write_video(tmp_path / "v.avi")
    times = csv_kw.pop("times", np.arange(0.0, 2.0, 0.05))
    csv = write_csv(tmp_path / "j.csv", times, **csv_kw)
    assert _cli(tmp_path, video, csv, *extra) == 1
    assert re.search(message, error_line())
    assert leftovers(tmp_path) == ["j.csv", "v.avi"]


def test_unreadable_video(tmp_path, error_line, leftovers):
    (tmp_path / "v.avi").write_bytes(b"RIFF" + bytes(1000))
    csv = write_csv(tmp_path / "j.csv", np.arange(0.0, 2.0, 0.05))
    assert _cli(tmp_path, tmp_path / "v.avi", csv) == 1
    assert re.search(r"video .*v.avi.* (cannot be opened|has no frame|does not say its frame rate)", error_line())
    assert leftovers(tmp_path) == ["j.csv", "v.avi"]


def test_missing_files(tmp_path, error_line):
    assert _cli(tmp_path, tmp_path / "none.avi", tmp_path / "none.csv") == 1
    assert "none.csv" in error_line()
