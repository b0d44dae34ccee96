"""LeRobot datasets of both layouts, built here as LeRobot writes them (Parquet through pyarrow,
AV1 through PyAV's SVT-AV1 encoder), 320x240, whose frames encode their own global index."""

import json
import math
from fractions import Fraction

import av
import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from perceptcore import data, load
from perceptcore.cli import main
from perceptcore.data.lerobot import LeRobotSettings, import_lerobot, parse_episodes
from perceptcore.data.shards import merge

FPS = 10
LENGTHS = [7, 5, 6]  # frames of episodes 0, 1, 2
NAMES = ["shoulder", "elbow", "wrist", "gripper", "base"]
PICKED = ["wrist", "shoulder", "gripper"]
CAMERA = "observation.images.front"
WRIST = "observation.images.wrist"  # a second camera's frames show their index + WRIST_SHIFT
WRIST_SHIFT = 100
BITS = 8  # the index, as black and white cells of the centred square


def frame_of(index: int) -> np.ndarray:
    """A 320x240 RGB frame: in its centred 240x240 square, a red strip on top, then a 2x4 grid
    of cells that are white where bit b of ``index`` is set."""
    frame = np.full((240, 320, 3), 90, np.uint8)
    square = frame[:, 40:280]
    square[:48] = (255, 0, 0)
    for b in range(BITS):
        row, col = divmod(b, 4)
        square[48 + row * 96 : 48 + (row + 1) * 96, col * 60 : (col + 1) * 60] = 255 if index >> b & 1 else 0
    return frame


def index_of(image: np.ndarray) -> int:
    """:func:`frame_of`'s index back from the imported [H, W, 3] image: the centred square
    alone (W = H) or the whole 4:3 frame (W = 4 H / 3)."""
    H, W = image.shape[:2]
    left = (W - H) / 2  # where the centred square starts
    value = 0
    for b in range(BITS):
        row, col = divmod(b, 4)
        y, x = int((48 + (row + 0.5) * 96) * H / 240), int(left + (col + 0.5) * 60 * H / 240)
        value |= int(image[y, x].mean() > 128) << b
    return value


def state_of(index: int) -> list[float]:
    return [index * 0.5 + 10 * j - 20 for j in range(len(NAMES))]


ENCODERS = {
    "av1": ("libsvtav1", {"crf": "20", "preset": "12"}),
    "h264": ("libx264", {"crf": "18"}),
    "hevc": ("libx265", {"crf": "18", "x265-params": "log-level=error"}),
}


def write_video(path, indices, codec="av1"):
    path.parent.mkdir(parents=True, exist_ok=True)
    encoder, options = ENCODERS[codec]
    with av.open(str(path), "w") as container:
        stream = container.add_stream(encoder, rate=Fraction(FPS))
        stream.width, stream.height, stream.pix_fmt = 320, 240, "yuv420p"
        stream.options = options
        for i in indices:
            frame = av.VideoFrame.from_ndarray(frame_of(i), format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def rows(episode: int, start: int, degrees: bool) -> dict:
    n = LENGTHS[episode]
    index = list(range(start, start + n))
    scale = 1.0 if degrees else math.pi / 180
    return {
        "observation.state": [[v * scale for v in state_of(i)] for i in index],
        "timestamp": [k / FPS for k in range(n)],
        "frame_index": list(range(n)),
        "episode_index": [episode] * n,
        "index": index,
    }


def features(names, cameras=(CAMERA,)) -> dict:
    video = {"dtype": "video", "shape": [240, 320, 3], "names": ["height", "width", "channels"]}
    return {
        "observation.state": {"dtype": "float32", "shape": [len(NAMES)], "names": names},
        **{camera: video for camera in cameras},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    }


def write_info(root, version, names, data_path, video_path, cameras=(CAMERA,)):
    (root / "meta").mkdir(parents=True, exist_ok=True)
    info = {
        "codebase_version": version,
        "robot_type": "so100",
        "fps": FPS,
        "chunks_size": 1000,
        "total_episodes": len(LENGTHS),
        "data_path": data_path,
        "video_path": video_path,
        "features": features(names, cameras),
    }
    (root / "meta" / "info.json").write_text(json.dumps(info))


def build_v21(root, codec="av1", names=NAMES, numbers=(0, 1, 2), listing=True, cameras=(CAMERA,)):
    """v2.1: a Parquet file and a video per episode and camera, degrees, names as a list; episode
    e of :data:`LENGTHS` published as index ``numbers[e]``, listed in meta/episodes.jsonl or not;
    camera k's frames show their index + k * WRIST_SHIFT."""
    write_info(
        root,
        "v2.1",
        names,
        "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        cameras,
    )
    start = 0
    with open(root / "meta" / "episodes.jsonl", "w") as f:
        for e, (number, n) in enumerate(zip(numbers, LENGTHS)):
            f.write(json.dumps({"episode_index": number, "tasks": ["pick"], "length": n}) + "\n")
            (root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
            table = {**rows(e, start, True), "episode_index": [number] * n}
            pq.write_table(pa.table(table), root / f"data/chunk-000/episode_{number:06d}.parquet")
            for k, camera in enumerate(cameras):
                shown = range(start + k * WRIST_SHIFT, start + n + k * WRIST_SHIFT)
                write_video(root / f"videos/chunk-000/{camera}/episode_{number:06d}.mp4", shown, codec)
            start += n
    if not listing:
        (root / "meta" / "episodes.jsonl").unlink()
    return root


@pytest.fixture(scope="module")
def v21(tmp_path_factory):
    return build_v21(tmp_path_factory.mktemp("v21"))


@pytest.fixture(scope="module")
def v30(tmp_path_factory):
    """v3.0: episodes 0 and 1 in data and video file-000, episode 2 in file-001; radians, names
    as a dict of one list."""
    root = tmp_path_factory.mktemp("v30")
    write_info(
        root,
        "v3.0",
        {"motors": NAMES},
        "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
    )
    files = [[0, 1], [2]]
    meta, start = [], 0
    for file_index, episodes in enumerate(files):
        table, video_indices, video_time = None, [], 0.0
        for e in episodes:
            part = pa.table(rows(e, start, False))
            table = part if table is None else pa.concat_tables([table, part])
            meta.append(
                {
                    "episode_index": e,
                    "data/chunk_index": 0,
                    "data/file_index": file_index,
                    "dataset_from_index": start,
                    "dataset_to_index": start + LENGTHS[e],
                    f"videos/{CAMERA}/chunk_index": 0,
                    f"videos/{CAMERA}/file_index": file_index,
                    f"videos/{CAMERA}/from_timestamp": video_time,
                    f"videos/{CAMERA}/to_timestamp": video_time + LENGTHS[e] / FPS,
                    "length": LENGTHS[e],
                }
            )
            video_indices += range(start, start + LENGTHS[e])
            video_time += LENGTHS[e] / FPS
            start += LENGTHS[e]
        (root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(table, root / f"data/chunk-000/file-{file_index:03d}.parquet")
        write_video(root / f"videos/{CAMERA}/chunk-000/file-{file_index:03d}.mp4", video_indices)
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(meta), root / "meta/episodes/chunk-000/file-000.parquet")
    return root


def check_store(path, episodes=(0, 1, 2), numbers=(0, 1, 2)):
    store = data.open(path)
    images = store.images(range(len(store))).numpy()
    seen = [index_of(image) for image in images]
    expected = [i for e in episodes for i in range(sum(LENGTHS[:e]), sum(LENGTHS[: e + 1]))]
    assert seen == expected, "every frame once, each the image of its own row"
    truth = np.radians([[state_of(i)[NAMES.index(j)] for j in PICKED] for i in seen])
    np.testing.assert_allclose(store.states.double().numpy(), truth, atol=1e-4)
    assert store.joint_names == PICKED and store.attrs["robot"] == "so100" and store.fps == FPS
    trajectories = [numbers[e] for e in episodes for _ in range(LENGTHS[e])]
    assert store.trajectory.tolist() == trajectories, "a trajectory per episode, numbered as published"
    red = images[:, 2, :, :].reshape(-1, 3).mean(0)
    assert red[0] > 200 and red[1] < 50 and red[2] < 50, f"RGB order: the red strip reads {red}"
    return store


@pytest.mark.parametrize(("layout", "unit"), [("v21", "deg"), ("v30", "rad")])
def test_both_layouts_import_every_frame_with_its_row(request, tmp_path, layout, unit, capsys):
    root = request.getfixturevalue(layout)
    out = tmp_path / "robot.h5"
    argv = ["data", "import-lerobot", str(root), "--camera", CAMERA, "--joints", ",".join(PICKED)]
    assert main([*argv, "--unit", unit, "--size", "64", "--splits", "train=1.0", "-o", str(out)]) == 0
    assert f"{sum(LENGTHS)} frames, 3 trajectories, 64px, robot so100" in capsys.readouterr().out
    check_store(out)
    videos = sorted((root / "videos").rglob("*.mp4"))
    assert len(videos) == (3 if layout == "v21" else 2)
    with av.open(str(videos[0])) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.codec.id == av.codec.Codec("av1", "r").id and (stream.width, stream.height) == (
            320,
            240,
        )


@pytest.mark.parametrize("codec", ["h264", "hevc"])
def test_h264_and_hevc_videos(tmp_path, codec):
    root = build_v21(tmp_path / codec, codec)
    settings = LeRobotSettings(CAMERA, joints=PICKED, unit="deg", image_size=64, splits="train=1.0")
    check_store(import_lerobot(root, tmp_path / "s.h5", settings, progress=False))
    with av.open(str(root / f"videos/chunk-000/{CAMERA}/episode_000000.mp4")) as container:
        assert container.streams.video[0].codec_context.name == codec


def test_episodes_select_and_degrees_logged_as_radians_are_flagged(v21, tmp_path, capsys):
    settings = LeRobotSettings(CAMERA, joints=PICKED, unit="deg", episodes="2,0:1", image_size=32, splits="train=1.0")
    check_store(import_lerobot(v21, tmp_path / "some.h5", settings, progress=False), episodes=(0, 2))
    assert parse_episodes("0:3,7") == [0, 1, 2, 7]
    import_lerobot(v21, tmp_path / "rad.h5", LeRobotSettings(CAMERA, image_size=16, splits="train=1.0"), progress=False)
    assert "import it again with --unit deg" in capsys.readouterr().err


@pytest.mark.parametrize("listing", [True, False])
def test_a_published_dataset_nested_names_gaps_and_whole_4_3_frames(tmp_path, listing, capsys):
    # As published datasets are: the names a list holding one list, episode indices with gaps
    # (listed, or only there as files), and frames kept whole at the camera's 4:3, at the size
    # given or by default 64 wide.
    root = build_v21(tmp_path / "published", names=[NAMES], numbers=(3, 7, 8), listing=listing)
    out = tmp_path / "wide.h5"
    argv = ["data", "import-lerobot", str(root), "--camera", CAMERA, "--joints", ",".join(PICKED), "--unit", "deg"]
    H, W = (60, 80) if listing else (48, 64)
    size = ["--size", "80x60"] if listing else []
    assert main([*argv, *size, "--splits", "train=2,test=1", "-o", str(out)]) == 0
    assert f"{sum(LENGTHS)} frames, 3 trajectories, {W}x{H}, robot so100" in capsys.readouterr().out
    store = check_store(out, numbers=(3, 7, 8))
    assert store.image_size == (H, W) and store.images([0]).shape == (1, H, W, 3)
    frame = cv2.resize(frame_of(0), (W, H), interpolation=cv2.INTER_AREA)
    assert np.abs(store.images([0]).numpy()[0].astype(int) - frame).mean() < 8, "the whole frame, not its square"
    assert sorted(len(set(data.open(out, split=name).trajectory.tolist())) for name in ("train", "test")) == [1, 2]


def test_a_time_offset_pairs_each_frame_with_the_state_it_shows(v21, tmp_path):
    # The frames lag the states by one frame: the frame of row i shows the state of row i - 1,
    # and the first frame of each episode, whose state was never logged, is left out.
    settings = LeRobotSettings(
        CAMERA, joints=PICKED, unit="deg", image_size=32, splits="train=1.0", time_offset=1 / FPS
    )
    store = data.open(import_lerobot(v21, tmp_path / "late.h5", settings, progress=False))
    seen = [index_of(image) for image in store.images(range(len(store))).numpy()]
    starts = np.cumsum([0, *LENGTHS[:-1]])
    assert seen == [i for s, n in zip(starts, LENGTHS) for i in range(s + 1, s + n)]
    truth = np.radians([[state_of(i - 1)[NAMES.index(j)] for j in PICKED] for i in seen])
    np.testing.assert_allclose(store.states.double().numpy(), truth, atol=1e-4)
    times = np.concatenate([np.arange(1, n) / FPS - 1 / FPS for n in LENGTHS])
    np.testing.assert_allclose(store.time.numpy(), times, atol=1e-6)
    assert store.attrs["source"]["time_offset"] == pytest.approx(1 / FPS)


def test_two_cameras_into_one_store_each_frame_with_its_row(tmp_path, capsys):
    root = build_v21(tmp_path / "two", cameras=(CAMERA, WRIST))
    out = tmp_path / "two.h5"
    argv = ["data", "import-lerobot", str(root), "--camera", CAMERA, "--camera", WRIST, "--size", "64x48"]
    assert main([*argv, "--joints", ",".join(PICKED), "--time-offset", "0.05", "-o", str(out)]) == 0
    assert "camera observation.images.wrist" in capsys.readouterr().out
    front, wrist = data.open(out, camera=CAMERA), data.open(out, camera=WRIST)
    assert front.cameras == [CAMERA, WRIST] and wrist.image_size == (48, 64)
    for view in (front, wrist):  # the size of the videos' frames that were cut and resized
        assert view.camera_attrs["source_frame_size"].tolist() == [240, 320]
    shown = [index_of(image) for image in front.images(range(len(front))).numpy()]
    assert [index_of(image) - WRIST_SHIFT for image in wrist.images(range(len(wrist))).numpy()] == shown
    assert np.array_equal(front.states, wrist.states) and len(shown) < sum(LENGTHS)
    assert data.info(out)["source"]["video_keys"] == [CAMERA, WRIST]


def test_names_default_to_state_i(v30, tmp_path):
    info = json.loads((v30 / "meta" / "info.json").read_text())
    root = tmp_path / "unnamed"
    (root / "meta").mkdir(parents=True)
    for sub in ("data", "videos"):
        (root / sub).symlink_to(v30 / sub)
    (root / "meta" / "episodes").symlink_to(v30 / "meta" / "episodes")
    info["features"]["observation.state"]["names"] = None
    (root / "meta" / "info.json").write_text(json.dumps(info))
    store = data.open(
        import_lerobot(root, tmp_path / "s.h5", LeRobotSettings(CAMERA, image_size=16, splits="train=1.0"))
    )
    assert store.joint_names == [f"state_{i}" for i in range(len(NAMES))]


def _broken(v21, tmp_path, change):
    """A copy of the v2.1 dataset (links to its files) with ``change`` applied."""
    root = tmp_path / "broken"
    (root / "meta").mkdir(parents=True)
    for sub in ("data", "videos"):
        (root / sub).symlink_to(v21 / sub)
    for name in ("info.json", "episodes.jsonl"):
        (root / "meta" / name).write_bytes((v21 / "meta" / name).read_bytes())
    change(root)
    return root


def _set_info(key, value):
    def change(root):
        info = json.loads((root / "meta" / "info.json").read_text())
        info[key] = value
        (root / "meta" / "info.json").write_text(json.dumps(info))

    return change


def test_a_size_that_is_no_size_is_a_usage_error(v21, tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["data", "import-lerobot", str(v21), "--camera", CAMERA, "--size", "80x", "-o", str(tmp_path / "s.h5")])
    assert stop.value.code == 2 and "'80x' is not an image size" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def _set_names(names):
    def change(root):
        info = json.loads((root / "meta" / "info.json").read_text())
        info["features"]["observation.state"]["names"] = names
        (root / "meta" / "info.json").write_text(json.dumps(info))

    return change


def _unlink_video(root):
    (root / "videos").unlink()
    (root / "videos/chunk-000" / CAMERA).mkdir(parents=True)


def _longer_episode(root):
    lines = (root / "meta" / "episodes.jsonl").read_text()
    (root / "data").unlink()
    (root / "data/chunk-000").mkdir(parents=True)
    for e in range(len(LENGTHS)):
        table = rows(e, sum(LENGTHS[:e]), True)
        if e == 1:
            table["timestamp"][-1] = 2.0  # a row 1.6 s after the video's last frame
        pq.write_table(pa.table(table), root / f"data/chunk-000/episode_{e:06d}.parquet")
    (root / "meta" / "episodes.jsonl").write_text(lines)


@pytest.mark.parametrize(
    ("args", "change", "message"),
    [
        (["--camera", "observation.images.top"], None, f"no camera 'observation.images.top'; its cameras: {CAMERA}"),
        (["--camera", CAMERA, "--joints", "wrist,knee"], None, "no joint 'knee'; its joints: shoulder, elbow, wrist"),
        (["--camera", CAMERA, "--state-key", "action"], None, "no feature 'action'; its features: episode_index"),
        (["--camera", CAMERA, "--episodes", "5"], None, "no episode 5; it has 0 to 2"),
        (["--camera", CAMERA, "--episodes", "3:1"], None, "not an episode index or a range"),
        (["--camera", CAMERA, "--time-offset", "nan"], None, "--time-offset must be a finite number"),
        (["--camera", CAMERA, "--size", "2000x1500"], None, r"--size must have sides in \[8, 1024\], got 2000x1500"),
        (["--camera", CAMERA], _set_names([["shoulder", "elbow"], ["wrist"]]), "not 5 distinct joint names"),
        (["--camera", CAMERA], lambda root: (root / "meta" / "info.json").unlink(), "is not a LeRobot dataset"),
        (["--camera", CAMERA], _set_info("codebase_version", "v1.6"), "codebase version 'v1.6'; perceptcore reads"),
        (["--camera", CAMERA], _unlink_video, "episode 0's video .*episode_000000.mp4' does not exist"),
        (["--camera", CAMERA], _longer_episode, r"episode 1: no frame of .* at 2\.000 s"),
    ],
)
def test_bad_input_is_one_line_and_leaves_nothing(v21, tmp_path, failing_cli, leftovers, args, change, message):
    import re

    root = _broken(v21, tmp_path, change) if change else v21
    out = tmp_path / "out"
    out.mkdir()
    code, err = failing_cli(
        ["data", "import-lerobot", str(root), *args, "--splits", "train=1.0", "-o", str(out / "s.h5")]
    )
    assert code == 1 and re.search(message, err), err
    assert leftovers(out) == []


def test_two_cameras_imported_trained_exported_and_tracked_with_a_source_each(tmp_path):
    root = build_v21(tmp_path / "two", cameras=(CAMERA, WRIST))
    store = tmp_path / "two.h5"
    argv = ["data", "import-lerobot", str(root), "--camera", CAMERA, "--camera", WRIST, "--size", "32"]
    assert main([*argv, "--splits", "reference=1,train=1,val=1", "-o", str(store)]) == 0
    runs = []
    for camera in (CAMERA, WRIST):
        run = tmp_path / camera
        train = ["train", "inverse", "--data", str(store), "--camera", camera, "--epochs", "1", "--batch-size", "4"]
        assert main([*train, "--device", "cpu", "-o", str(run)]) == 0
        runs += ["--inverse", str(run)]
    model_file = tmp_path / "two.pcm"
    assert main(["export", *runs, "-o", str(model_file)]) == 0
    model = load(model_file)
    assert list(model.views) == [CAMERA, WRIST] and model.view(WRIST).info["frame_size"] == [240, 320]
    videos = root / "videos" / "chunk-000"
    sources = [f"--source={name}={videos / name / 'episode_000001.mp4'}" for name in (CAMERA, WRIST)]
    out = tmp_path / "track"
    assert main(["track", str(model_file), *sources, "--method", "inverse", "-o", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == LENGTHS[1] and list(summary["cameras"]) == [CAMERA, WRIST]
    assert all(camera["frames"] == LENGTHS[1] for camera in summary["cameras"].values())


def test_episodes_imported_in_shards_merge_into_the_import_of_all(v30, tmp_path, same_store):
    settings = LeRobotSettings(CAMERA, image_size=16, splits="train=1,test=1,val=1")
    whole = import_lerobot(v30, tmp_path / "whole.h5", settings, progress=False)
    parts = [import_lerobot(v30, tmp_path / f"p{i}.h5", settings, shard=f"{i}/2", progress=False) for i in range(2)]
    assert [data.open(p).trajectory.unique().tolist() for p in parts] == [[0], [1, 2]]
    same_store(whole, merge(parts, tmp_path / "merged.h5", progress=False))
    # Each part's splits are the whole import's, there: part 0 holds the first episode's frames.
    first = LENGTHS[0]
    for split in ("train", "val", "test"):
        indices = data.open(whole, split=split).indices.numpy()
        assert data.open(parts[0], split=split).indices.tolist() == indices[indices < first].tolist()


def test_an_import_on_a_cluster_equals_one_process(v21, scheduler, tmp_path, same_store):
    argv = ["--quiet", "data", "import-lerobot", str(v21), "--camera", CAMERA, "--size", "16", "--unit", "deg"]
    assert main([*argv, "-o", str(tmp_path / "one.h5")]) == 0
    assert main([*argv, "--cluster", scheduler, "--shards", "3", "-o", str(tmp_path / "c.h5")]) == 0
    same_store(tmp_path / "one.h5", tmp_path / "c.h5")


def test_a_shard_that_fails_on_the_cluster_is_named_and_leaves_nothing(
    v21, scheduler, tmp_path, failing_cli, leftovers
):
    root = tmp_path / "broken"
    (root / "meta").mkdir(parents=True)
    (root / "data").symlink_to(v21 / "data")
    for name in ("info.json", "episodes.jsonl"):
        (root / "meta" / name).write_bytes((v21 / "meta" / name).read_bytes())
    for e in range(len(LENGTHS)):
        video = root / f"videos/chunk-000/{CAMERA}/episode_{e:06d}.mp4"
        video.parent.mkdir(parents=True, exist_ok=True)
        source = v21 / video.relative_to(root)
        video.write_bytes(source.read_bytes() if e < 2 else b"\x00not a video" * 50)
    out = tmp_path / "out"
    out.mkdir()
    argv = ["data", "import-lerobot", str(root), "--camera", CAMERA, "--size", "16", "--cluster", scheduler]
    code, err = failing_cli([*argv, "--shards", "3", "-o", str(out / "s.h5")])
    assert code == 1 and "shard 2/3 failed on the cluster: episode 2's video" in err, err
    assert leftovers(out) == []
