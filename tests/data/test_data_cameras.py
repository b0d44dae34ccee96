"""Stores of several synchronised cameras: rendered, written, read per camera, described, shown;
one-camera stores keep their layout."""

from pathlib import Path

import h5py
import numpy as np
import pytest

from perceptcore import data
from perceptcore.cli import main
from perceptcore.data import sim
from perceptcore.data.preview import preview
from perceptcore.data.store import Camera, StoreWriter


@pytest.fixture(scope="module")
def ring(tmp_path_factory):
    """arm4 seen by three cameras, 24 uniform states at 24 px."""
    folder = tmp_path_factory.mktemp("ring")
    return sim.generate(folder / "ring.h5", n=24, image_size=24, cameras=3, seed=3, progress=False)


def test_each_camera_sees_the_same_states_from_its_own_side(ring):
    first = data.open(ring, split="train")
    assert first.cameras == ["cam0", "cam1", "cam2"] and first.camera == "cam0"
    views = [data.open(ring, split="train", camera=name) for name in first.cameras]
    for view in views:
        assert np.array_equal(view.states, first.states) and view.image_size == (24, 24)
        assert view[0]["mask"].shape == (24, 24) and (view[0]["mask"] == 1).any()
    images = [view.images(range(len(view))).numpy() for view in views]
    assert not np.array_equal(images[0], images[1]) and not np.array_equal(images[1], images[2])
    eyes = [np.linalg.inv(view.camera_attrs["camera_extrinsics"])[:3, 3] for view in views]
    target = np.array(first.attrs["source"]["camera"]["target"])
    offsets = [eye - target for eye in eyes]
    assert np.allclose([o[2] for o in offsets], offsets[0][2]), "every camera at cam0's height"
    assert np.allclose([np.hypot(*o[:2]) for o in offsets], np.hypot(*offsets[0][:2])), "and distance"
    turns = np.degrees([np.arctan2(o[1], o[0]) - np.arctan2(offsets[0][1], offsets[0][0]) for o in offsets]) % 360
    assert np.allclose(turns, [0, 120, 240], atol=1e-6)


def test_a_camera_step_turns_the_ring_by_that_many_degrees(tmp_path):
    store = sim.generate(tmp_path / "side.h5", n=4, image_size=16, cameras=3, camera_step=90, progress=False)
    views = [data.open(store, camera=name) for name in ("cam0", "cam1", "cam2")]
    eyes = [np.linalg.inv(view.camera_attrs["camera_extrinsics"])[:3, 3] for view in views]
    target = np.array(views[0].attrs["source"]["camera"]["target"])
    angles = [np.degrees(np.arctan2(*(eye - target)[1::-1])) for eye in eyes]
    assert np.allclose((np.array(angles) - angles[0]) % 360, [0, 90, 180], atol=1e-6)
    assert views[0].attrs["source"]["camera_step"] == 90 and "source_frame_size" not in views[0].camera_attrs
    with pytest.raises(ValueError, match="camera_step must be in"):
        sim.generate(tmp_path / "x.h5", n=4, image_size=16, cameras=2, camera_step=400, progress=False)


def test_a_ring_renders_the_same_bytes_with_any_workers(ring, tmp_path):
    again = sim.generate(tmp_path / "again.h5", n=24, image_size=24, cameras=3, seed=3, workers=2, progress=False)
    with h5py.File(ring, "r") as a, h5py.File(again, "r") as b:
        for name in ("images", "masks", "cameras/cam1/images", "cameras/cam2/masks"):
            assert np.array_equal(a[name][()], b[name][()]), name
        assert a.attrs["schema_version"] == 2 and list(a["cameras"]) == ["cam1", "cam2"]


def test_info_and_preview_show_every_camera(ring, tmp_path, capsys):
    summary = data.info(ring)
    assert list(summary["cameras"]) == ["cam0", "cam1", "cam2"]
    assert all(c["image_size"] == [24, 24] and c["optional"] == ["masks"] for c in summary["cameras"].values())
    assert main(["data", "info", str(ring)]) == 0
    out = capsys.readouterr().out
    assert "camera cam1" in out and "camera cam2" in out
    sheet = preview(ring, tmp_path / "ring.png", count=4)
    single = sim.generate(tmp_path / "one.h5", n=24, image_size=24, seed=3, progress=False)
    one = preview(single, tmp_path / "one.png", count=4)
    import cv2

    assert cv2.imread(str(sheet)).shape[0] > 3 * cv2.imread(str(one)).shape[0]


def test_a_one_camera_store_keeps_its_layout(tmp_path):
    path = sim.generate(tmp_path / "one.h5", n=6, image_size=16, progress=False)
    with h5py.File(path, "r") as f:
        assert f.attrs["schema_version"] == 1 and "camera_names" not in f.attrs and "cameras" not in f
    assert data.open(path).cameras == ["camera"]
    with pytest.raises(ValueError, match=r"has no camera 'cam1'; it has camera"):
        data.open(path, camera="cam1")


def _writer(path, **kw):
    return StoreWriter(
        path, joint_names=["a"], image_size=8, robot="toy", source={}, cameras=[Camera("side", (12, 20))], **kw
    )


def test_the_writer_takes_each_cameras_frames_and_refuses_a_missing_one(tmp_path, leftovers):
    frames = {"images": np.zeros((2, 8, 8, 3), np.uint8), "states": np.zeros((2, 1), np.float32)}
    frames |= {"trajectory": np.arange(2), "time": np.zeros(2)}
    with _writer(tmp_path / "s.h5", camera_name="top") as writer:
        writer.append(views={"side": {"images": np.ones((2, 12, 20, 3), np.uint8)}}, **frames)
        path = writer.close({"train": np.arange(2)})
    side = data.open(path, camera="side")
    assert side.cameras == ["top", "side"] and side.image_size == (12, 20) and int(side.images([1]).max()) == 1
    with pytest.raises(ValueError, match=r"needs the frames of cameras \['side'\]"), _writer(tmp_path / "t.h5") as w:
        w.append(**frames)
    with pytest.raises(ValueError, match=r"camera 'side''s images must have shape \[2, 12, 20, 3\]"):
        with _writer(tmp_path / "u.h5") as w:
            w.append(views={"side": {"images": np.ones((2, 8, 8, 3), np.uint8)}}, **frames)
    with pytest.raises(ValueError, match="the cameras' names must differ"):
        StoreWriter(
            tmp_path / "v.h5", joint_names=["a"], image_size=8, robot="toy", source={}, cameras=[Camera("camera", 8)]
        )
    assert leftovers(tmp_path) == ["s.h5"]


def test_a_store_that_lists_a_camera_it_lacks_is_refused(ring, tmp_path):
    broken = tmp_path / "broken.h5"
    broken.write_bytes(ring.read_bytes())
    with h5py.File(broken, "a") as f:
        del f["cameras/cam2"]
    with pytest.raises(ValueError, match="lists camera 'cam2' but has no group cameras/cam2"):
        data.open(broken)


FIXTURE = Path(__file__).parent / "fixtures" / "store_v1.h5"  # written by the StoreWriter of one-camera stores


def _fixture_arrays():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (5, 8, 12, 3), dtype=np.uint8)
    states = rng.normal(size=(5, 2)).astype(np.float32)
    return images, states, rng.integers(0, 3, (5, 8, 12), dtype=np.uint8)


def _layout(path):
    """Every dataset's name, dtype, shape, chunks, filter and values, and every attribute."""
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, ds: out.setdefault(name, _describe(ds)))
        out["attrs"] = {k: np.asarray(v).tolist() for k, v in f.attrs.items()}
    return out


def _describe(ds):
    if not isinstance(ds, h5py.Dataset):
        return None
    return (str(ds.dtype), ds.shape, ds.chunks, ds.compression, ds.compression_opts, ds[()].tolist())


def test_a_store_written_before_several_cameras_reads_and_is_written_alike(tmp_path):
    images, states, masks = _fixture_arrays()
    old = data.open(FIXTURE, split="test")
    assert old.cameras == ["camera"] and old.image_size == (8, 12) and old.attrs["schema_version"] == 1
    assert np.array_equal(old.images([0, 1]).numpy(), images[3:]) and np.array_equal(old[1]["mask"], masks[4])
    np.testing.assert_array_equal(old.states.numpy(), states[3:])
    source = {"made by": "perceptcore 0.x StoreWriter"}
    with StoreWriter(
        tmp_path / "new.h5",
        joint_names=["a", "b"],
        image_size=(8, 12),
        robot="toy",
        source=source,
        fps=30.0,
        masks=True,
    ) as writer:
        writer.append(
            images=images, states=states, trajectory=np.array([0, 0, 0, 1, 1]), time=np.arange(5) / 30, masks=masks
        )
        path = writer.close({"train": np.arange(3), "test": np.array([3, 4])})
    assert _layout(path) == _layout(FIXTURE)
