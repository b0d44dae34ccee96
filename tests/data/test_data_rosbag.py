"""The ROS bag importer on real bags that rosbags writes here: ROS1, and ROS2 with sqlite3 and
mcap storage. Ground truth: joint i moves as (i + 1) * t + 0.1 i, so the interpolated state of
each image is known; image k is filled with a colour that encodes k."""

import re

import cv2
import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

import perceptcore.data as data
from perceptcore.cli import main
from perceptcore.data.rosbag import BagError, RosbagSettings, import_rosbags
from perceptcore.data.shards import merge

JOINTS = ["shoulder", "elbow", "wrist"]


def truth(t):
    return np.stack([(i + 1) * np.asarray(t) + 0.1 * i for i in range(len(JOINTS))], axis=-1)


def colour(k):
    return np.array([10 * k % 250, 100, 255 - 10 * k % 250], np.uint8)  # RGB


def write_bag(
    path,
    kind,
    *,
    image_times,
    joint_times,
    encoding="rgb8",
    compressed=False,
    nan_at=None,
    joint_msgtype="sensor_msgs/msg/JointState",
    shape=(24, 32),
    side_times=(),
):
    ts = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
    T = ts.types
    if kind == "ros1":
        writer, serialize = Writer1(path), ts.serialize_ros1
    else:
        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer, serialize = Writer2(path, version=9, storage_plugin=plugin), ts.serialize_cdr

    def header(t):
        stamp = T["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int(round((t - int(t)) * 1e9)))
        fields = {"seq": 0} if kind == "ros1" else {}
        return T["std_msgs/msg/Header"](**fields, stamp=stamp, frame_id="cam")

    rng = np.random.default_rng(0)
    messages = []
    for t in joint_times:
        names = JOINTS + ["gripper"]
        order = rng.permutation(len(names))  # publishers order joints differently
        pos = np.append(truth(t), 0.5)
        if nan_at is not None and abs(t - nan_at) < 1e-9:
            pos[1] = np.nan
        msg = T["sensor_msgs/msg/JointState"](
            header=header(t),
            name=[names[i] for i in order],
            position=pos[order],
            velocity=np.zeros(0),
            effort=np.zeros(0),
        )
        messages.append((t, "/joint_states", msg, joint_msgtype))
    H, W = shape
    for k, t in enumerate(image_times):
        rgb = np.tile(colour(k), (H, W, 1))
        if compressed:
            ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            msg = T["sensor_msgs/msg/CompressedImage"](header=header(t), format="png", data=png.ravel())
            messages.append((t, "/camera/image", msg, "sensor_msgs/msg/CompressedImage"))
            continue
        pixels = {
            "rgb8": rgb,
            "bgr8": rgb[..., ::-1],
            "rgba8": np.dstack([rgb, np.full((H, W), 255, np.uint8)]),
            "bgra8": np.dstack([rgb[..., ::-1], np.full((H, W), 255, np.uint8)]),
            "mono8": rgb[..., :1],
            "16UC1": np.zeros((H, W, 2), np.uint8),
        }[encoding]
        msg = T["sensor_msgs/msg/Image"](
            header=header(t),
            height=H,
            width=W,
            encoding=encoding,
            is_bigendian=0,
            step=W * pixels.shape[2],
            data=np.ascontiguousarray(pixels).ravel(),
        )
        messages.append((t, "/camera/image", msg, "sensor_msgs/msg/Image"))
    for k, t in enumerate(side_times):  # a second camera: 16x16 frames of colour(k + 3)
        rgb = np.tile(colour(k + 3), (16, 16, 1))
        msg = T["sensor_msgs/msg/Image"](
            header=header(t), height=16, width=16, encoding="rgb8", is_bigendian=0, step=48, data=rgb.ravel()
        )
        messages.append((t, "/side/image", msg, "sensor_msgs/msg/Image"))
    with writer:
        connections = {}
        for t, topic, msg, msgtype in sorted(messages, key=lambda m: m[0]):
            if topic not in connections:
                real = msg.__msgtype__
                connections[topic] = (
                    writer.add_connection(topic, real, typestore=ts)
                    if msgtype == real
                    else writer.add_connection(topic, msgtype, typestore=ts)
                )
            writer.write(connections[topic], int(t * 1e9) + 7, serialize(msg, msg.__msgtype__))
    return path


def bag_name(tmp_path, kind, name="rec"):
    return tmp_path / (f"{name}.bag" if kind == "ros1" else name)


IMAGE_TIMES = 100.0 + np.arange(0, 3.0, 1 / 15)  # 45 images at 15 fps from t = 100 s
# Joints at 50 Hz with a gap from 100.98 to 101.61 s: images in it are dropped and a new trajectory starts.
JOINT_TIMES = 100.0 + np.concatenate([np.arange(-0.2, 0.99, 0.02), np.arange(1.61, 3.2, 0.02)])


def test_a_time_offset_and_the_camera_s_aspect_by_default(tmp_path):
    # The 32x24 images lagging the joints by 0.05 s: each is paired with the joints 0.05 s before
    # its stamp, and the store keeps the camera's 4:3 at 64 px wide.
    bag = write_bag(bag_name(tmp_path, "mcap"), "mcap", image_times=IMAGE_TIMES, joint_times=JOINT_TIMES)
    common = {"image_topic": "/camera/image", "joint_topic": "/joint_states", "joints": JOINTS, "progress": False}
    out = import_rosbags([str(bag)], tmp_path / "late.h5", time_offset=0.05, **common)
    ds = data.open(out)
    assert ds.image_size == (48, 64)
    np.testing.assert_allclose(ds.states.numpy(), truth(ds.time.numpy()), atol=1e-4)
    shown = IMAGE_TIMES - 0.05
    assert np.isin(np.round(ds.time.numpy(), 6), np.round(shown, 6)).all()


def test_two_image_topics_are_one_store_with_a_camera_each(tmp_path, capsys):
    side_times = 100.01 + np.arange(0, 2.0, 1 / 30)  # 30 frames/s, 10 ms late, ending near 102 s
    bag = write_bag(
        bag_name(tmp_path, "mcap"), "mcap", image_times=IMAGE_TIMES, joint_times=JOINT_TIMES, side_times=side_times
    )
    argv = ["data", "import-rosbag", str(bag), "--image-topic", "/camera/image", "--image-topic", "/side/image"]
    assert (
        main([*argv, "--joint-topic", "/joint_states", "--joints", ",".join(JOINTS), "-o", str(tmp_path / "o.h5")]) == 0
    )
    assert "camera side.image" in capsys.readouterr().out
    rows, side = data.open(tmp_path / "o.h5", camera="camera.image"), data.open(tmp_path / "o.h5", camera="side.image")
    assert rows.cameras == ["camera.image", "side.image"] and side.image_size == (64, 64)
    assert rows.camera_attrs["source_frame_size"].tolist() == [24, 32]
    times = rows.time.numpy()
    assert times.max() < side_times[-1] + 1 / 60, "rows after the side camera's last frame are dropped"
    nearest = np.abs(side_times[None] - times[:, None]).argmin(1)
    seen = side.images(range(len(side))).numpy()[:, 0, 0]
    np.testing.assert_array_equal(seen, np.stack([colour(k + 3) for k in nearest]))
    np.testing.assert_allclose(rows.states.numpy(), truth(times), atol=1e-4)


@pytest.mark.parametrize("kind", ["ros1", "sqlite3", "mcap"])
def test_import_pairs_by_header_stamp(tmp_path, kind):
    bag = write_bag(bag_name(tmp_path, kind), kind, image_times=IMAGE_TIMES, joint_times=JOINT_TIMES)
    out = import_rosbags(
        [str(bag)],
        tmp_path / "out.h5",
        image_topic="/camera/image",
        joint_topic="/joint_states",
        joints=JOINTS,
        image_size=16,
        max_gap=0.1,
        progress=False,
    )
    ds = data.open(out)
    assert ds.image_size == (16, 16)
    kept = (IMAGE_TIMES < 100.98) | (IMAGE_TIMES > 101.61)
    expected_times = IMAGE_TIMES[kept]
    np.testing.assert_allclose(ds.time.numpy(), expected_times, atol=1e-6)
    np.testing.assert_allclose(ds.states.numpy(), truth(expected_times), atol=1e-4)
    assert ds.joint_names == JOINTS
    # One trajectory before the gap, one after.
    after = expected_times > 101.5
    assert (ds.trajectory.numpy() == after.astype(int)).all()
    images = ds.images(range(len(ds))).numpy()
    for row, k in enumerate(np.flatnonzero(kept)):
        assert np.abs(images[row].astype(int) - colour(k)).max() <= 1
    assert abs(ds.fps - 15.0) < 1e-6


@pytest.mark.parametrize("encoding", ["bgr8", "rgba8", "bgra8", "mono8"])
def test_encodings(tmp_path, encoding):
    bag = write_bag(tmp_path / "e.bag", "ros1", image_times=IMAGE_TIMES[:3], joint_times=JOINT_TIMES, encoding=encoding)
    ds = data.open(
        import_rosbags(
            [str(bag)],
            tmp_path / "o.h5",
            image_topic="/camera/image",
            joint_topic="/joint_states",
            joints=JOINTS,
            image_size=8,
            progress=False,
        )
    )
    image = ds.images([1]).numpy()[0]
    want = np.full(3, colour(1)[0]) if encoding == "mono8" else colour(1)
    assert (image == want).all()


def test_compressed_images_and_several_bags(tmp_path):
    a = write_bag(tmp_path / "a.bag", "ros1", image_times=IMAGE_TIMES[:5], joint_times=JOINT_TIMES, compressed=True)
    b = write_bag(tmp_path / "b.bag", "ros1", image_times=IMAGE_TIMES[:4], joint_times=JOINT_TIMES)
    ds = data.open(
        import_rosbags(
            [str(a), str(b)],
            tmp_path / "o.h5",
            image_topic="/camera/image",
            joint_topic="/joint_states",
            joints=JOINTS,
            image_size=8,
            progress=False,
        )
    )
    assert len(ds) == 9 and ds.trajectory.tolist() == [0] * 5 + [1] * 4  # each bag its own trajectory
    assert (ds.images([2]).numpy()[0] == colour(2)).all()


def _cli(tmp_path, bag, *extra):
    return main(
        [
            "data",
            "import-rosbag",
            str(bag),
            "--image-topic",
            "/camera/image",
            "--joint-topic",
            "/joint_states",
            "--joints",
            ",".join(JOINTS),
            "--size",
            "8",
            "-o",
            str(tmp_path / "out.h5"),
            *extra,
        ]
    )


def test_cli_import_and_info(tmp_path, capsys):
    bag = write_bag(tmp_path / "r.bag", "ros1", image_times=IMAGE_TIMES, joint_times=JOINT_TIMES)
    assert _cli(tmp_path, bag) == 0
    out = capsys.readouterr().out
    assert "frames, 2 trajectories" in out and "joint shoulder" in out


@pytest.mark.parametrize(
    "make, extra, message",
    [
        (dict(), ["--image-topic", "/cam/missing"], "has no topic '/cam/missing'; its topics: /camera/image"),
        (
            dict(),
            ["--joints", "shoulder,knee"],
            "joint 'knee' is not in '/joint_states' .* it has elbow, gripper, shoulder, wrist",
        ),
        (dict(nan_at=JOINT_TIMES[3]), [], "joint elbow is NaN"),
        (dict(encoding="16UC1"), [], "encoding '16UC1' is not supported"),
        (dict(joint_times=JOINT_TIMES + 50), [], "no image has joint samples within --max-gap"),
        (dict(image_times=[]), [], "topic '/camera/image' .* has no messages|has no topic '/camera/image'"),
        (dict(joint_msgtype="std_msgs/msg/String"), [], "is std_msgs/msg/String, not sensor_msgs/msg/JointState"),
    ],
)
def test_bad_bags(tmp_path, error_line, make, extra, message, leftovers):
    if make.get("joint_msgtype"):
        bag = _bag_with_wrong_type(tmp_path / "in.bag")
    else:
        bag = write_bag(
            tmp_path / "in.bag", "ros1", **{"image_times": IMAGE_TIMES[:5], "joint_times": JOINT_TIMES, **make}
        )
    assert _cli(tmp_path, bag, *extra) == 1
    assert re.search(message, error_line())
    assert leftovers(tmp_path) == ["in.bag"]


def _bag_with_wrong_type(path):
    ts = get_typestore(Stores.ROS1_NOETIC)
    with Writer1(path) as w:
        c = w.add_connection("/joint_states", "std_msgs/msg/String", typestore=ts)
        w.write(c, 1, ts.serialize_ros1(ts.types["std_msgs/msg/String"](data="x"), "std_msgs/msg/String"))
        c = w.add_connection("/camera/image", "sensor_msgs/msg/Image", typestore=ts)
    return path


@pytest.mark.parametrize("content", [b"", b"#ROSBAG V2.0\n" + bytes(range(256)) * 8])
def test_corrupt_or_empty_files(tmp_path, error_line, content, leftovers):
    (tmp_path / "in.bag").write_bytes(content)
    assert _cli(tmp_path, tmp_path / "in.bag") == 1
    assert "in.bag' cannot be read" in error_line()
    assert leftovers(tmp_path) == ["in.bag"]


def test_missing_bag(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.bag"):
        import_rosbags(["nowhere.bag"], tmp_path / "o.h5", image_topic="/i", joint_topic="/j", joints=["a"])


def test_bag_error_is_a_value_error():
    assert issubclass(BagError, ValueError)


@pytest.fixture(scope="module")
def three_bags(tmp_path_factory):
    """Three bags of two cameras: a ROS1 one whose joint log has a gap (two trajectories), an
    mcap one at 10 frames/s of wider frames (resized to the first bag's size), a ROS1 one of
    compressed images."""
    folder = tmp_path_factory.mktemp("bags")
    side = 100.01 + np.arange(0, 3.0, 1 / 30)
    later = 200.0 + np.arange(0, 2.0, 1 / 10)
    return [
        str(write_bag(folder / "a.bag", "ros1", image_times=IMAGE_TIMES, joint_times=JOINT_TIMES, side_times=side)),
        str(
            write_bag(
                folder / "b",
                "mcap",
                image_times=later,
                joint_times=200.0 + np.arange(-0.2, 2.2, 0.02),
                shape=(30, 50),
                side_times=later + 0.01,
            )
        ),
        str(
            write_bag(
                folder / "c.bag",
                "ros1",
                image_times=IMAGE_TIMES[:12],
                joint_times=JOINT_TIMES,
                compressed=True,
                side_times=side,
            )
        ),
    ]


BAG_SETTINGS = RosbagSettings(
    image_topic=["/camera/image", "/side/image"],
    joint_topic="/joint_states",
    joints=JOINTS,
    splits="train=2,val=1,test=0.5",
)


@pytest.mark.parametrize("count", [1, 2, 3])
def test_bags_imported_in_shards_merge_into_the_import_of_all(three_bags, tmp_path, same_store, count):
    whole = import_rosbags(three_bags, tmp_path / "whole.h5", BAG_SETTINGS, progress=False)
    parts = [
        import_rosbags(three_bags, tmp_path / f"p{i}.h5", BAG_SETTINGS, shard=f"{i}/{count}", progress=False)
        for i in range(count)
    ]
    assert sorted(data.open(whole).trajectory.unique().tolist()) == [0, 1, 2, 3]
    assert data.open(whole).image_size == (48, 64)  # the first bag's 4:3, not the second's 5:3
    if count == 3:  # the first bag's two trajectories, then one a bag
        assert [data.open(p).trajectory.unique().tolist() for p in parts] == [[0, 1], [2], [3]]
    same_store(whole, merge(parts, tmp_path / "merged.h5", progress=False))


def test_bags_on_a_cluster_equal_one_process_and_more_shards_than_bags_fail(
    three_bags, scheduler, tmp_path, same_store, failing_cli
):
    argv = ["--quiet", "data", "import-rosbag", *three_bags, "--image-topic", "/camera/image"]
    argv += ["--joint-topic", "/joint_states", "--joints", ",".join(JOINTS)]
    assert main([*argv, "-o", str(tmp_path / "one.h5")]) == 0
    assert main([*argv, "--cluster", scheduler, "--shards", "2", "-o", str(tmp_path / "c.h5")]) == 0
    same_store(tmp_path / "one.h5", tmp_path / "c.h5")
    code, err = failing_cli([*argv, "--shard", "0/4", "-o", str(tmp_path / "s.h5")])
    assert code == 1 and "the work has 3 bags, fewer than the 4 shards" in err, err
    assert not (tmp_path / "s.h5").exists()
