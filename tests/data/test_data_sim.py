import numpy as np
import pybullet_data
import pytest

import perceptcore.data as data
from perceptcore.data import sim
from perceptcore.data.scenes import Renderer, make_scene, renderer_for


@pytest.mark.parametrize("scene, occluder, dof", [("arm4", False, 4), ("arm4", True, 4), ("dual6", False, 6)])
@pytest.mark.parametrize("mode", sim.MODES)
def test_scene_and_mode(tmp_path, scene, occluder, dof, mode):
    path = sim.generate(
        tmp_path / "d.h5",
        scene=scene,
        occluder=occluder,
        mode=mode,
        n=4,
        trajectories=2,
        frames=3,
        image_size=32,
        seed=1,
        progress=False,
    )
    ds = data.open(path)
    assert len(ds) == (4 if mode == "uniform" else 6) and ds.states.shape[1] == dof
    masks = np.stack([ds[i]["mask"].numpy() for i in range(len(ds))])
    assert (masks == 1).any(axis=(1, 2)).all(), "the robot is in every frame"
    assert (masks == 2).any() == occluder
    images = ds.images(range(len(ds))).numpy()
    assert images.std() > 20, "a textured scene, not a blank image"
    if scene == "dual6":
        assert ds.joint_names[0].startswith("left_") and ds.joint_names[3].startswith("right_")


def test_robot_changes_the_image(arm4_uniform):
    ds = data.open(arm4_uniform)
    a, b = ds[0], ds[1]
    assert not np.array_equal(a["state"], b["state"])
    assert (a["mask"] != b["mask"]).sum() > 10


def test_supersampled_colours_are_the_mean_of_a_finer_render():
    spec = make_scene("arm4")
    state = np.array([-0.8, 0.5, 0.0, -0.8])
    renderers = [Renderer(spec, 16, supersample=2), Renderer(spec, 16), Renderer(spec, 32)]
    try:
        (rgb, mask, depth), (point_rgb, point_mask, point_depth), (fine, _, _) = (r.render(state) for r in renderers)
    finally:
        for r in renderers:
            r.close()
    mean = np.rint(fine.reshape(16, 2, 16, 2, 3).astype(np.float32).mean(axis=(1, 3))).astype(np.uint8)
    assert np.array_equal(rgb, mean) and not np.array_equal(rgb, point_rgb)
    assert np.array_equal(mask, point_mask) and np.array_equal(depth, point_depth), "mask and depth: pixel centres"


def test_a_supersampled_store_is_rendered_again_alike(tmp_path):
    kw = dict(scene="arm4", n=3, image_size=16, seed=5, progress=False)
    store = data.open(sim.generate(tmp_path / "aa.h5", supersample=2, **kw))
    plain = data.open(sim.generate(tmp_path / "plain.h5", **kw))
    assert store.attrs["source"]["supersample"] == 2 and plain.attrs["source"]["supersample"] == 1
    assert np.array_equal(store.states, plain.states) and not np.array_equal(store.images([0]), plain.images([0]))
    renderer = renderer_for(store.attrs)
    try:
        assert np.array_equal(renderer.render(store.states[0].double().numpy())[0], store.images([0])[0].numpy())
    finally:
        renderer.close()


def test_same_seed_same_bytes_with_any_workers(tmp_path):
    kw = dict(scene="arm4", mode="linear", trajectories=2, frames=4, image_size=16, seed=7, progress=False)
    one = sim.generate(tmp_path / "one.h5", workers=1, **kw)
    two = sim.generate(tmp_path / "two.h5", workers=2, **kw)
    assert one.read_bytes() == two.read_bytes()
    other = sim.generate(tmp_path / "other.h5", workers=1, **{**kw, "seed": 8})
    assert other.read_bytes() != one.read_bytes()


def test_distractors_move_in_front_of_the_robot_and_are_masked(tmp_path):
    kw = dict(
        scene="arm4", mode="smooth", trajectories=2, frames=30, max_speed=30, image_size=32, seed=4, progress=False
    )
    one = sim.generate(tmp_path / "one.h5", distractors=3, workers=1, **kw)
    two = sim.generate(tmp_path / "two.h5", distractors=3, workers=2, **kw)
    assert one.read_bytes() == two.read_bytes(), "the same bytes with any number of workers"
    store, clean = data.open(one), data.open(sim.generate(tmp_path / "clean.h5", **kw))
    assert store.attrs["source"]["distractors"] == 3 and np.array_equal(store.states, clean.states)
    masks = np.stack([store[i]["mask"].numpy() for i in range(len(store))])
    clean_masks = np.stack([clean[i]["mask"].numpy() for i in range(len(clean))])
    shown = (masks == 3).sum((1, 2))
    assert (shown > 0).mean() > 0.5 and len(set(map(tuple, (masks == 3).reshape(len(masks), -1)[:5]))) > 1
    hidden = ((clean_masks == 1) & (masks == 3)).sum((1, 2)) / (clean_masks == 1).sum((1, 2))
    assert hidden.max() > 0.05, "at some frames a distractor covers part of the robot"
    assert np.array_equal(masks == 1, (clean_masks == 1) & (masks != 3)), "robot pixels are the ones left visible"
    with pytest.raises(ValueError, match=r"distractors must be in \[0, 8\]"):
        sim.generate(tmp_path / "bad.h5", distractors=9, **kw)


def test_linear_speed_bound_and_smooth_curvature(tmp_path):
    lin = data.open(
        sim.generate(
            tmp_path / "l.h5",
            mode="linear",
            trajectories=3,
            frames=30,
            image_size=16,
            seed=2,
            max_speed=10.0,
            progress=False,
        )
    )
    smooth = data.open(
        sim.generate(
            tmp_path / "s.h5",
            mode="smooth",
            trajectories=3,
            frames=30,
            image_size=16,
            seed=2,
            max_speed=10.0,
            progress=False,
        )
    )
    for ds in (lin, smooth):
        for t in np.unique(ds.trajectory):
            states = ds.states[ds.trajectory == t].double().numpy()
            speed = np.abs(np.diff(states, axis=0)) * 30.0
            assert speed.max() <= np.radians(10.0) * 1.001
            assert np.all(np.diff(ds.time[ds.trajectory == t].numpy()) > 0)
            accel = np.abs(np.diff(states, 2, axis=0)).max()
            if ds is lin:
                assert accel < 1e-5, "linear: constant velocity"
            else:
                assert accel > 1e-6, "smooth: varying velocity"


def test_user_urdf(tmp_path):
    urdf = f"{pybullet_data.getDataPath()}/kuka_iiwa/model.urdf"
    path = sim.generate(
        tmp_path / "u.h5",
        scene="urdf",
        urdf=urdf,
        joints=["lbr_iiwa_joint_2", "lbr_iiwa_joint_4"],
        n=3,
        image_size=32,
        progress=False,
    )
    ds = data.open(path)
    assert ds.joint_names == ["lbr_iiwa_joint_2", "lbr_iiwa_joint_4"] and ds.attrs["robot"] == "model"
    assert all((ds[i]["mask"] == 1).any() for i in range(3))


@pytest.mark.parametrize(
    "kw, message",
    [
        (dict(scene="arm5"), "unknown scene 'arm5'"),
        (dict(mode="spiral"), "unknown mode 'spiral'"),
        (dict(n=0), "n must be >= 1"),
        (dict(image_size=4), "image_size must be in"),
        (dict(scene="urdf"), "needs urdf FILE and joints"),
        (dict(scene="urdf", urdf="nowhere.urdf", joints=["a"]), "URDF 'nowhere.urdf' does not exist"),
        (
            dict(scene="urdf", urdf=f"{pybullet_data.getDataPath()}/kuka_iiwa/model.urdf", joints=["elbow"]),
            "joint 'elbow' is not in .*; it has lbr_iiwa_joint_1",
        ),
        (dict(splits="train=2.5"), "splits"),
        (dict(supersample=0), "supersample must be in"),
    ],
)
def test_generate_rejects(tmp_path, kw, message, leftovers):
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        sim.generate(tmp_path / "bad.h5", **{"n": 2, "image_size": 16, "progress": False, **kw})
    assert leftovers(tmp_path) == []
