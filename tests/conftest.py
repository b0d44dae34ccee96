import os

import numpy as np
import pytest
import torch

# Progress bars also where stderr is not a terminal: tests read them to know a command is at work.
os.environ["PERCEPTCORE_PROGRESS"] = "always"

IMAGE_BAG_START = 100.0  # header stamp of an image bag's first image, seconds
IMAGE_BAG_FPS = 15.0


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    np.random.seed(0)


@pytest.fixture(scope="session")
def tiny_arm4(tmp_path_factory):
    """A tiny arm4 dataset for the model and experiment tests: 32 px, 160 frames."""
    from perceptcore.data import sim

    path = tmp_path_factory.mktemp("arm4") / "arm4.h5"
    return sim.generate(
        path,
        scene="arm4",
        mode="uniform",
        n=160,
        image_size=32,
        seed=5,
        progress=False,
        splits="reference=0.4,train=0.4,val=0.1,test=0.1",
    )


@pytest.fixture
def leftovers():
    """Files in a folder, temporary ones included: after a failed command there must be none."""
    return lambda folder: sorted(p.name for p in folder.iterdir())


@pytest.fixture
def error_line(capsys):
    """The CLI's last stderr line (progress bars come before it), checked to be a plain error
    line with no traceback."""

    def read() -> str:
        err = capsys.readouterr().err
        assert "Traceback" not in err
        line = err.strip().splitlines()[-1]
        assert line.startswith("perceptcore: error: "), err
        return line

    return read


@pytest.fixture
def failing_cli(capsys, error_line):
    """Runs the CLI on arguments it must refuse: returns its exit status (1 for perceptcore's
    own errors, 2 for argparse's) and the error text, checked to carry no traceback."""
    from perceptcore.cli import main

    def run(args) -> tuple[int, str]:
        try:
            code = main(args)
        except SystemExit as exit:  # argparse's own errors
            err = capsys.readouterr().err
            assert "Traceback" not in err, err
            return exit.code, err
        return code, error_line()

    return run


@pytest.fixture(scope="session")
def write_image_bag():
    """Writes an image-only ROS 2 bag (MCAP) of RGB frames [T, H, W, 3] with rosbags; the
    header stamps start at IMAGE_BAG_START and the log times lag them by 5 ms. Returns the
    stamps."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    def write(path, frames, topic="/camera/color"):
        ts = get_typestore(Stores.ROS2_HUMBLE)
        T = ts.types
        stamps = IMAGE_BAG_START + np.arange(len(frames)) / IMAGE_BAG_FPS
        with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            connection = writer.add_connection(topic, "sensor_msgs/msg/Image", typestore=ts)
            for t, rgb in zip(stamps, frames):
                sec = int(t)
                stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)))
                H, W = rgb.shape[:2]
                msg = T["sensor_msgs/msg/Image"](
                    header=T["std_msgs/msg/Header"](stamp=stamp, frame_id="cam"),
                    height=H,
                    width=W,
                    encoding="rgb8",
                    is_bigendian=0,
                    step=3 * W,
                    data=np.ascontiguousarray(rgb).ravel(),
                )
                writer.write(connection, int(t * 1e9) + 5_000_000, ts.serialize_cdr(msg, msg.__msgtype__))
        return stamps

    return write


_BOX_ARM = """<?xml version="1.0"?>
<robot name="box_arm">
  <material name="orange"><color rgba="0.9 0.5 0.1 1"/></material>
  <material name="grey"><color rgba="0.3 0.3 0.35 1"/></material>
  <link name="base"><inertial><mass value="1"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>
    <visual><geometry><box size="0.2 0.2 0.1"/></geometry><material name="grey"/></visual>
    <collision><geometry><box size="0.2 0.2 0.1"/></geometry></collision></link>
  <link name="upper"><inertial><mass value="1"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>
    <visual><origin xyz="0 0 0.2"/><geometry><box size="0.05 0.05 0.4"/></geometry>
    <material name="orange"/></visual></link>
  <link name="fore"><inertial><mass value="1"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>
    <visual><origin xyz="0 0 0.16"/><geometry><box size="0.04 0.04 0.32"/></geometry>
    <material name="grey"/></visual></link>
  <link name="hand"><inertial><mass value="1"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>
    <visual><origin xyz="0.05 0 0.03"/><geometry><box size="0.12 0.03 0.06"/></geometry>
    <material name="orange"/></visual></link>
  <joint name="yaw" type="revolute"><parent link="base"/><child link="upper"/><origin xyz="0 0 0.05"/>
    <axis xyz="0 0 1"/><limit lower="-2.5" upper="2.5" effort="1" velocity="1"/></joint>
  <joint name="elbow" type="revolute"><parent link="upper"/><child link="fore"/><origin xyz="0 0 0.4"/>
    <axis xyz="0 1 0"/><limit lower="-1.5" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="wrist" type="continuous"><parent link="fore"/><child link="hand"/><origin xyz="0 0 0.32"/>
    <axis xyz="0 0 1"/></joint>
</robot>
"""


@pytest.fixture(scope="session")
def box_arm(tmp_path_factory):
    """A URDF of a three-joint arm made of boxes (yaw and elbow revolute, a continuous wrist):
    a robot that is none of the project's scenes, and quick to render."""
    path = tmp_path_factory.mktemp("urdf") / "box_arm.urdf"
    path.write_text(_BOX_ARM)
    return path


@pytest.fixture(scope="module")
def chromium():
    """A headless Chromium driven by Selenium (Debian's chromium and chromium-driver, which
    scripts/test.sh installs); file:// pages may load the files beside them. One per test module,
    quit after it, so that no browser is left to compete for the cores with the training tests
    (a headless Chromium's own renderer can spin while it waits)."""
    import shutil

    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    browser, driver = shutil.which("chromium"), shutil.which("chromedriver")
    assert browser and driver, "Chromium and its driver are missing: scripts/setup.sh --tests installs them"
    options = Options()
    options.binary_location = browser
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--allow-file-access-from-files",
        "--autoplay-policy=no-user-gesture-required",
    ):
        options.add_argument(flag)
    session = webdriver.Chrome(service=Service(driver), options=options)
    try:
        yield session
    finally:
        session.quit()


@pytest.fixture(scope="session")
def two_camera_ring(tmp_path_factory):
    """arm4 seen by two cameras, 32 px, 8 smooth trajectories of 32 frames, and runs on it: an
    inverse CNN per camera, cam1's 2-NN-FLOW and cam0's DECONV."""
    from perceptcore.cli import main
    from perceptcore.data import sim

    folder = tmp_path_factory.mktemp("ring")
    store = sim.generate(
        folder / "ring.h5",
        mode="smooth",
        trajectories=8,
        frames=32,
        image_size=32,
        cameras=2,
        seed=5,
        progress=False,
        splits="reference=3,train=3,val=1,test=1",
    )
    runs = {}
    for name, args in {
        "inverse": ["inverse", "--epochs", "2", "--camera", "cam1"],
        "inverse0": ["inverse", "--epochs", "2"],
        "knn": ["forward", "--model", "knnflow", "--k", "2", "--epochs", "1", "--camera", "cam1"],
        "deconv0": ["forward", "--model", "deconv", "--epochs", "1"],
    }.items():
        runs[name] = folder / name
        argv = ["train", *args[:1], "--data", str(store), "--batch-size", "16", "--device", "cpu", *args[1:]]
        assert main([*argv, "-o", str(runs[name])]) == 0
    return store, runs


@pytest.fixture(scope="session")
def two_cameras(two_camera_ring, tmp_path_factory):
    """The model file of both cameras (cam0's DECONV and inverse CNN, cam1's 2-NN-FLOW and
    inverse CNN) and what export printed."""
    import contextlib
    import io

    from perceptcore.cli import main

    store, runs = two_camera_ring
    path = tmp_path_factory.mktemp("two") / "two.pcm"
    argv = ["export", "--forward", str(runs["deconv0"]), "--forward", str(runs["knn"])]
    argv += ["--inverse", str(runs["inverse0"]), "--inverse", str(runs["inverse"]), "-o", str(path)]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(argv) == 0
    return path, printed.getvalue()


@pytest.fixture(scope="module")
def scheduler():
    """A real two-worker Dask cluster on the loopback, reached by its address as a remote one;
    one a test module, stopped after it."""
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",
        scheduler_kwargs={"dashboard": False},
    ) as cluster:
        yield cluster.scheduler_address
