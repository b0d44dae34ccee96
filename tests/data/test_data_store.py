import h5py
import numpy as np
import pytest
import torch

import perceptcore.data as data
from perceptcore.data import StoreWriter
from perceptcore.data.store import ONE_CAMERA_SCHEMA


def _write(path, frames=6, n=2, size=8, **kw):
    with StoreWriter(
        path, joint_names=[f"j{i}" for i in range(n)], image_size=size, robot="toy", source={"test": True}, **kw
    ) as w:
        rng = np.random.default_rng(0)
        w.append(
            images=rng.integers(0, 255, (frames, size, size, 3), dtype=np.uint8),
            states=rng.normal(size=(frames, n)).astype(np.float32),
            trajectory=np.arange(frames) // 2,
            time=np.arange(frames) / 30.0,
        )
        return w.close({"train": np.arange(4), "test": np.arange(4, frames)})


def test_layout_and_attributes(arm4_linear):
    with h5py.File(arm4_linear) as f:
        assert f["images"].dtype == np.uint8 and f["images"].shape == (48, 32, 32, 3)
        assert f["images"].chunks == (1, 32, 32, 3) and f["images"].compression == "gzip"
        assert f["states"].dtype == np.float32 and f["states"].shape == (48, 4)
        assert f["trajectory"].dtype == np.int64 and f["time"].dtype == np.float64
        assert f["masks"].shape == (48, 32, 32) and f["depth"].dtype == np.float32
        assert set(f["splits"]) == {"reference", "train", "val", "test"}
        assert f.attrs["schema_version"] == ONE_CAMERA_SCHEMA
        assert list(f.attrs["image_size"]) == [32, 32]
        assert f.attrs["camera_intrinsics"].shape == (3, 3) and f.attrs["camera_extrinsics"].shape == (4, 4)
        assert f.attrs["fps"] == 30.0


def test_dataset_items(arm4_linear):
    ds = data.open(arm4_linear, split="train")
    item = ds[0]
    assert item["image"].shape == (3, 32, 32) and item["image"].dtype == torch.float32
    assert 0 <= item["image"].min() and item["image"].max() <= 1
    with h5py.File(arm4_linear) as f:
        row = int(item["index"])
        assert torch.equal(item["image"], torch.from_numpy(f["images"][row]).permute(2, 0, 1) / 255)
        assert torch.equal(item["state"], torch.from_numpy(f["states"][row]))
        assert torch.equal(item["mask"], torch.from_numpy(f["masks"][row]))
        assert item["depth"].shape == (32, 32)
    assert torch.equal(
        ds.images([0, 1]).permute(0, 3, 1, 2).float() / 255, torch.stack([ds[0]["image"], ds[1]["image"]])
    )
    assert ds.joint_names == [f"lbr_iiwa_joint_{i}" for i in range(1, 5)]
    assert len(data.open(arm4_linear)) == 48
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_depth_is_metres_and_masks_mark_the_robot(arm4_linear):
    ds = data.open(arm4_linear)
    item = ds[0]
    robot = item["mask"] == 1
    assert 0.05 < robot.float().mean() < 0.5
    # The camera is about 1.9 m from the arm's base and sees the floor behind it.
    assert 1.0 < item["depth"][robot].median() < 3.0
    assert item["depth"][~robot].max() > item["depth"][robot].median()


def test_dataloader_with_workers(arm4_linear):
    ds = data.open(arm4_linear, split="train")
    ds[0]  # opens a handle in this process; workers must open their own
    loader = torch.utils.data.DataLoader(ds, batch_size=5, num_workers=2)
    batches = list(loader)
    images = torch.cat([b["image"] for b in batches])
    assert torch.equal(images, torch.stack([ds[i]["image"] for i in range(len(ds))]))
    assert torch.equal(torch.cat([b["index"] for b in batches]), ds.indices)


def test_writer_round_trip_and_no_leftovers(tmp_path, leftovers):
    path = _write(tmp_path / "toy.h5")
    assert leftovers(tmp_path) == ["toy.h5"]
    summary = data.info(path)
    assert summary["frames"] == 6 and summary["trajectories"] == 3
    assert summary["splits"] == {"train": {"frames": 4, "trajectories": 2}, "test": {"frames": 2, "trajectories": 1}}


def test_writer_left_without_close_leaves_nothing(tmp_path, leftovers):
    with (
        pytest.raises(RuntimeError),
        StoreWriter(tmp_path / "x.h5", joint_names=["a"], image_size=8, robot="toy", source={}) as w,
    ):
        w.append(images=np.zeros((1, 8, 8, 3), np.uint8), states=np.zeros((1, 1)), trajectory=[0], time=[0.0])
        raise RuntimeError("interrupted")
    assert leftovers(tmp_path) == []


def test_writer_rejects_bad_batches(tmp_path, leftovers):
    with StoreWriter(tmp_path / "x.h5", joint_names=["a", "b"], image_size=8, robot="toy", source={}) as w:
        with pytest.raises(ValueError, match=r"images must have shape \[1, 8, 8, 3\], got \[1, 8, 9, 3\]"):
            w.append(images=np.zeros((1, 8, 9, 3), np.uint8), states=np.zeros((1, 2)), trajectory=[0], time=[0.0])
        with pytest.raises(ValueError, match="states contain NaN"):
            w.append(images=np.zeros((1, 8, 8, 3), np.uint8), states=[[0.0, np.nan]], trajectory=[0], time=[0.0])
        with pytest.raises(ValueError, match="append needs exactly"):
            w.append(images=np.zeros((1, 8, 8, 3), np.uint8), states=np.zeros((1, 2)))
        with pytest.raises(ValueError, match="no frames to write"):
            w.close({})
    assert leftovers(tmp_path) == []


def test_open_errors(tmp_path, arm4_uniform):
    with pytest.raises(FileNotFoundError, match="missing.h5"):
        data.open(tmp_path / "missing.h5")
    (tmp_path / "junk.h5").write_bytes(b"not an hdf5 file at all")
    with pytest.raises(ValueError, match="junk.h5.*not a readable HDF5 file"):
        data.open(tmp_path / "junk.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["states"] = np.zeros((2, 2))
    with pytest.raises(ValueError, match="not a perceptcore store: it lacks images, trajectory, time"):
        data.open(tmp_path / "other.h5")
    with pytest.raises(ValueError, match="has no split 'training'; it has"):
        data.open(arm4_uniform, split="training")


def test_a_store_written_with_the_lzf_filter_opens(tmp_path, arm4_linear):
    copy = tmp_path / "lzf.h5"
    copy.write_bytes(arm4_linear.read_bytes())
    with h5py.File(copy, "a") as f:
        images = f["images"][()]
        del f["images"]
        f.create_dataset("images", data=images, chunks=(1, *images.shape[1:]), compression="lzf")
    ds = data.open(copy, split="train")
    assert torch.equal(ds.images(range(len(ds))), data.open(arm4_linear, split="train").images(range(len(ds))))
