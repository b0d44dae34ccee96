import json
import re

import numpy as np
import pytest

from perceptcore import data
from perceptcore.cli import main
from perceptcore.data import sim
from perceptcore.data.camera import View
from perceptcore.data.scenes import renderer_for

JOINTS = ["yaw", "elbow", "wrist"]


@pytest.fixture(scope="module")
def framed(box_arm, tmp_path_factory):
    """400 uniform frames of the box arm with the default camera, at 32 px."""
    path = tmp_path_factory.mktemp("framed") / "arm.h5"
    return sim.generate(path, scene="urdf", urdf=str(box_arm), joints=JOINTS, n=400, image_size=32, progress=False)


def test_default_camera_frames_the_robot(framed):
    summary = data.info(framed)
    extent = summary["robot_extent"]
    assert extent["span"] >= 0.9, extent
    assert extent["frames_touching_border"] <= 0.01, extent
    camera = summary["source"]["camera"]
    assert camera["placed"] == "framed" and camera["fov"] == 50.0
    # The camera looks at the robot from outside its reach (the arm is at most 0.83 m long).
    assert np.linalg.norm(np.subtract(camera["eye"], camera["target"])) > 0.83


def test_a_framed_store_renders_again_as_stored(framed):
    ds = data.open(framed)
    renderer = renderer_for(ds.attrs)
    try:
        for row in (0, 7):
            rgb, mask, _ = renderer.render(ds.states[row].double().numpy())
            assert np.array_equal(rgb, ds.images([row])[0].numpy())
    finally:
        renderer.close()


def test_continuous_joints_are_sampled_over_a_turn_and_noted(framed, capsys):
    ds = data.open(framed)
    wrist = ds.states[:, 2].numpy()
    assert wrist.min() < -2.8 and wrist.max() > 2.8 and np.abs(wrist).max() <= np.pi
    assert ds.attrs["source"]["unlimited_joints"] == ["wrist"]
    assert main(["data", "info", str(framed)]) == 0
    out = capsys.readouterr().out
    assert "joint wrist" in out and "no URDF limits: sampled over +-180 deg" in out
    assert "joint yaw" in out and out.count("no URDF limits") == 1
    assert "% of the pixels on average; its extent spans" in out and "camera: eye" in out


def test_given_camera_and_joint_ranges(box_arm, tmp_path, capsys):
    camera = tmp_path / "camera.json"
    camera.write_text(json.dumps({"eye": [2.0, 0.5, 1.0], "target": [0.0, 0.0, 0.4], "fov": 40}))
    out = tmp_path / "given.h5"
    assert (
        main(
            [
                "data",
                "generate",
                "--urdf",
                str(box_arm),
                "--joints",
                ",".join(JOINTS),
                "--n",
                "40",
                "--size",
                "32",
                "--camera",
                str(camera),
                "--joint-range",
                "yaw=-0.3:0.2",
                "--joint-range",
                "wrist=0:1",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    ds = data.open(out)
    source = ds.attrs["source"]
    assert source["camera"] == {"eye": [2.0, 0.5, 1.0], "target": [0.0, 0.0, 0.4], "fov": 40.0, "placed": "given"}
    assert source["joint_ranges"]["yaw"] == [-0.3, 0.2] and source["joint_ranges"]["elbow"] == [-1.5, 1.5]
    assert source["unlimited_joints"] == []
    states = ds.states.numpy()
    assert states[:, 0].min() >= -0.3 and states[:, 0].max() <= 0.2 and states[:, 0].max() - states[:, 0].min() > 0.3
    assert states[:, 2].min() >= 0 and states[:, 2].max() <= 1
    # The stored extrinsics are the given camera's: the target projects to the image centre.
    K, E = np.asarray(ds.attrs["camera_intrinsics"]), np.asarray(ds.attrs["camera_extrinsics"])
    uvw = K @ (E @ np.array([0.0, 0.0, 0.4, 1.0]))[:3]
    np.testing.assert_allclose(uvw[:2] / uvw[2], [15.5, 15.5], atol=1e-6)
    assert np.isclose(K[0, 0], 16 / np.tan(np.radians(20)))


def test_a_small_robot_draws_a_warning(box_arm, tmp_path, capsys):
    path = sim.generate(
        tmp_path / "far.h5",
        scene="urdf",
        urdf=str(box_arm),
        joints=JOINTS,
        n=16,
        image_size=32,
        view=View((6.0, 0.0, 2.0), (0.0, 0.0, 0.4)),
        progress=False,
    )
    err = capsys.readouterr().err
    share = data.info(path)["robot_extent"]["mean_share"]
    assert share < 0.03
    assert f"warning: the robot covers {100 * share:.1f}% of the pixels" in err and "--joint-range" in err


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--camera-eye", "1,0,1"], "give both --camera-eye and --camera-target"),
        (["--camera-eye", "1,0", "--camera-target", "0,0,0"], "'1,0' is not three finite numbers"),
        (["--camera-eye", "0,0,2", "--camera-target", "0,0,0"], "looks straight up or down"),
        (["--camera-eye", "1,0,1", "--camera-target", "1,0,1"], "eye and target are the same point"),
        (["--fov", "0"], r"--fov must be in \[1, 170\] degrees"),
        (["--camera", "{o}/none.json"], "none.json' cannot be read"),
        (["--camera", "{o}/bad.json"], "bad.json' is not JSON"),
        (["--camera", "{o}/partial.json"], "needs both eye and target"),
        (["--camera", "{o}/extra.json"], "unknown key zoom"),
        (["--joint-range", "yaw=1:0"], "'yaw=1:0' is not NAME=LO:HI"),
        (["--joint-range", "knee=0:1"], "--joint-range knee: not one of the driven --joints"),
        (["--joint-range", "yaw=0:1", "--joint-range", "yaw=0:2"], "--joint-range gives yaw twice"),
    ],
)
def test_bad_camera_and_range_options(box_arm, tmp_path, extra, message, failing_cli):
    (tmp_path / "bad.json").write_text("{eye")
    (tmp_path / "partial.json").write_text('{"eye": [1, 0, 1]}')
    (tmp_path / "extra.json").write_text('{"eye": [1, 0, 1], "target": [0, 0, 0], "zoom": 2}')
    extra = [e.replace("{o}", str(tmp_path)) for e in extra]
    code, err = failing_cli(
        [
            "data",
            "generate",
            "--urdf",
            str(box_arm),
            "--joints",
            ",".join(JOINTS),
            "--n",
            "2",
            "--size",
            "16",
            *extra,
            "-o",
            str(tmp_path / "a.h5"),
        ]
    )
    assert re.search(message, err), err
    assert code in (1, 2)
    assert not (tmp_path / "a.h5").exists()


def test_camera_options_are_for_urdf_robots(tmp_path, error_line):
    assert main(["data", "generate", "--fov", "30", "--n", "2", "-o", str(tmp_path / "a.h5")]) != 0
    assert "the camera and joint-range options are for --urdf robots" in error_line()


def test_a_view_comes_back_from_its_matrices(framed):
    ds = data.open(framed)
    view = View.from_matrices(np.asarray(ds.attrs["camera_intrinsics"]), np.asarray(ds.attrs["camera_extrinsics"]))
    camera = ds.attrs["source"]["camera"]
    np.testing.assert_allclose(view.eye, camera["eye"], atol=1e-5)  # the matrices are stored in float32
    assert np.isclose(view.fov, camera["fov"])
    ahead = np.subtract(camera["target"], camera["eye"])
    np.testing.assert_allclose(np.subtract(view.target, view.eye), ahead / np.linalg.norm(ahead), atol=1e-5)
