"""Every command with its bad inputs, as a user mistypes them or meets them in foreign files:
wrong types, NaN and infinity, negative sizes, missing, truncated and corrupt files, stores of
the wrong layout, images of the wrong shape, bags without the topic, output folders that do not
exist. Each case must exit 1 with one line on stderr, ``perceptcore: error: ...`` naming the
input, no traceback, and leave the folder as it was."""

import json
import re
import shutil

import h5py
import numpy as np
import pytest

from perceptcore.cli import main


def corrupt_store(path, edit):
    """A copy of a valid store with ``edit(h5py.File)`` applied."""
    with h5py.File(path, "a") as f:
        edit(f)
    return path


def replace(name, value):
    def edit(f):
        del f[name]
        f[name] = value

    return edit


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, tiny_arm4, write_image_bag):
    """The files the cases read: good ones (a store, runs) and bad ones of every kind."""
    d = tmp_path_factory.mktemp("inputs")
    store = d / "arm4.h5"
    shutil.copy(tiny_arm4, store)
    common = ["--data", str(store), "--device", "cpu", "--epochs", "1", "--batch-size", "16"]
    assert main(["train", "forward", "--model", "knnflow", *common, "-o", str(d / "knn")]) == 0
    assert main(["train", "forward", "--model", "nn", "--data", str(store), "-o", str(d / "nn")]) == 0
    assert main(["train", "inverse", *common, "-o", str(d / "inv")]) == 0
    text = d / "notes.txt"
    text.write_text("not a dataset\n")
    truncated = d / "truncated.h5"
    truncated.write_bytes(store.read_bytes()[: store.stat().st_size // 3])
    with h5py.File(d / "foreign.h5", "w") as f:
        f["data"] = np.zeros(3)
    bad = {}
    for name, edit in {
        "float_images": replace("images", np.zeros((160, 32, 32, 3), np.float32)),
        "wrong_shape": replace("images", np.zeros((160, 32, 30, 3), np.uint8)),
        "three_joints": replace("states", np.zeros((160, 3), np.float32)),
        "short_time": replace("time", np.zeros(10)),
        "bad_split": replace("splits/train", np.array([0, 1000])),
        "no_joint_names": lambda f: f.attrs.__delitem__("joint_names"),
        "newer": lambda f: f.attrs.__setitem__("schema_version", 9),
        "no_reference": lambda f: f["splits"].__delitem__("reference"),
    }.items():
        bad[name] = corrupt_store(shutil.copy(store, d / f"{name}.h5"), edit)
    with h5py.File(d / "empty.h5", "w") as f:
        for key, shape, dtype in (
            ("images", (0, 32, 32, 3), np.uint8),
            ("states", (0, 4), np.float32),
            ("trajectory", (0,), np.int64),
            ("time", (0,), np.float64),
        ):
            f[key] = np.zeros(shape, dtype)
        with h5py.File(store) as g:
            f.attrs.update(dict(g.attrs))
    csv_rows = "time,a,b\n0.0,0.1,0.2\n0.1,nan,0.2\n"
    (d / "nan.csv").write_text(csv_rows)
    (d / "states_bom.csv").write_bytes("\ufefftime,lbr_iiwa_joint_1\n0,0\n".encode())
    (d / "states_nan.csv").write_text(
        "lbr_iiwa_joint_1,lbr_iiwa_joint_2,lbr_iiwa_joint_3,lbr_iiwa_joint_4\n0,nan,0,0\n"
    )
    write_image_bag(d / "images_only", np.zeros((2, 8, 8, 3), np.uint8))
    return {
        "store": store,
        "text": text,
        "truncated": truncated,
        "foreign": d / "foreign.h5",
        "empty": d / "empty.h5",
        "knn": d / "knn",
        "nn": d / "nn",
        "inv": d / "inv",
        "bag": d / "images_only",
        "d": d,
        **bad,
    }


CASES = [
    # data generate
    (["data", "generate", "--n", "0", "-o", "{o}/a.h5"], "--n must be >= 1, got 0"),
    (["data", "generate", "--n", "-5", "-o", "{o}/a.h5"], "--n must be >= 1, got -5"),
    (["data", "generate", "--size", "4", "-o", "{o}/a.h5"], r"--size must be in \[8, 1024\], got 4"),
    (["data", "generate", "--size", "5000", "-o", "{o}/a.h5"], r"--size must be in \[8, 1024\], got 5000"),
    (["data", "generate", "--supersample", "0", "-o", "{o}/a.h5"], r"--supersample must be in \[1, 8\], got 0"),
    (["data", "generate", "--fps", "nan", "-o", "{o}/a.h5"], "--max-speed and --fps must be > 0, got 10.0 and nan"),
    (["data", "generate", "--max-speed", "-1", "-o", "{o}/a.h5"], "--max-speed and --fps must be > 0"),
    (["data", "generate", "--workers", "0", "-o", "{o}/a.h5"], "--workers must be >= 1, got 0"),
    (["data", "generate", "--cameras", "9", "-o", "{o}/a.h5"], r"--cameras must be in \[1, 8\], got 9"),
    (["data", "generate", "--splits", "train=abc", "-o", "{o}/a.h5"], "size 'abc' of 'train' is not a number"),
    (["data", "generate", "--splits", "train=0.8,test=0.8", "-o", "{o}/a.h5"], "add up to 1.6 > 1"),
    (["data", "generate", "--mode", "smooth", "--trajectories", "0", "-o", "{o}/a.h5"], "--trajectories must be >= 1"),
    (["data", "generate", "--mode", "linear", "--frames", "0", "-o", "{o}/a.h5"], "--frames must be >= 1"),
    (["data", "generate", "--n", "2", "-o", "{o}/missing/a.h5"], "output folder .*missing' does not exist"),
    (["data", "generate", "--n", "2", "-o", "{o}"], "is a directory"),
    (["data", "generate", "--urdf", "{o}/robot.urdf", "--joints", "j1", "-o", "{o}/a.h5"], "robot.urdf"),
    # data info and preview: files that are not stores, or stores of the wrong layout
    (["data", "info", "{o}/none.h5"], "dataset .*none.h5' does not exist"),
    (["data", "info", "{text}"], "notes.txt' is not a readable HDF5 file"),
    (["data", "info", "{truncated}"], "truncated.h5' is not a readable HDF5 file"),
    (["data", "info", "{foreign}"], "foreign.h5' is not a perceptcore store: it lacks images, states"),
    (["data", "info", "{no_joint_names}"], "lacks the attribute 'joint_names'"),
    (["data", "info", "{float_images}"], r"images must be uint8 \[160, 32, 32, 3\], got float32"),
    (["data", "info", "{wrong_shape}"], r"images must be uint8 \[160, 32, 32, 3\], got uint8 \[160, 32, 30, 3\]"),
    (["data", "info", "{three_joints}"], r"states must be float \[160, 4\], got float32 \[160, 3\]"),
    (["data", "info", "{short_time}"], r"time must be float \[160\], got float64 \[10\]"),
    (["data", "info", "{bad_split}"], r"split 'train' must hold frame indices in \[0, 160\)"),
    (["data", "info", "{empty}"], "it has no frames"),
    (["data", "info", "{newer}"], "has schema version 9; this perceptcore reads up to 2"),
    (["data", "preview", "{store}", "--split", "nope", "-o", "{o}/p.png"], "has no split 'nope'"),
    (["data", "preview", "{float_images}", "-o", "{o}/p.png"], "images must be uint8"),
    (["data", "preview", "{store}", "-o", "{o}/missing/p.png"], "output folder .*missing' does not exist"),
    # importers
    (
        ["data", "import-video", "{o}/none.mp4", "--csv", "{d}/nan.csv", "--joints", "a", "-o", "{o}/v.h5"],
        "CSV .*nan.csv', line 3: a is NaN",
    ),
    (
        ["data", "import-video", "{text}", "--csv", "{d}/states_bom.csv", "--joints", "x", "-o", "{o}/v.h5"],
        "has no column 'x'; its columns: time, lbr_iiwa_joint_1",
    ),
    (
        ["data", "import-video", "{text}", "--csv", "{d}/nan.csv", "--joints", "a", "--size", "0", "-o", "{o}/v.h5"],
        r"--size must have sides in \[8, 1024\], got 0x0",
    ),
    (
        ["data", "import-video", "{text}", "--csv", "{d}/nan.csv", "--joints", "a", "--fps", "-1", "-o", "{o}/v.h5"],
        "--max-gap and --fps must be > 0",
    ),
    (
        [
            "data",
            "import-rosbag",
            "{o}/none.bag",
            "--image-topic",
            "/c",
            "--joint-topic",
            "/j",
            "--joints",
            "a",
            "-o",
            "{o}/b.h5",
        ],
        "bag .*none.bag' does not exist",
    ),
    (
        [
            "data",
            "import-rosbag",
            "{bag}",
            "--image-topic",
            "/camera/color",
            "--joint-topic",
            "/joint_states",
            "--joints",
            "a",
            "-o",
            "{o}/b.h5",
        ],
        "has no topic '/joint_states'; its topics: /camera/color",
    ),
    (
        [
            "data",
            "import-rosbag",
            "{bag}",
            "--image-topic",
            "/camera/color",
            "--joint-topic",
            "/j",
            "--joints",
            "a",
            "--max-gap",
            "0",
            "-o",
            "{o}/b.h5",
        ],
        "--max-gap must be > 0",
    ),
    # train forward
    (
        ["train", "forward", "--model", "knnflow", "--data", "{store}", "--bottleneck", "0", "-o", "{o}/r"],
        "--bottleneck must be >= 1, got 0",
    ),
    (
        ["train", "forward", "--model", "knnflow", "--data", "{store}", "--device", "bogus", "-o", "{o}/r"],
        "--device 'bogus' is not a device",
    ),
    (
        ["train", "forward", "--model", "knnflow", "--data", "{store}", "--flow-scale", "nan", "-o", "{o}/r"],
        "--flow-scale must be a finite number > 0, got nan",
    ),
    (
        ["train", "forward", "--model", "knnflow", "--data", "{store}", "--lr", "nan", "-o", "{o}/r"],
        "--lr must be a finite number > 0, got nan",
    ),
    (
        ["train", "forward", "--model", "deconv", "--data", "{store}", "--lr", "-1", "-o", "{o}/r"],
        "--lr must be a finite number > 0",
    ),
    (
        ["train", "forward", "--model", "deconv", "--data", "{store}", "--batch-size", "0", "-o", "{o}/r"],
        "--batch-size must be >= 1, got 0",
    ),
    (
        ["train", "forward", "--model", "deconv", "--data", "{store}", "--epochs", "0", "-o", "{o}/r"],
        "--epochs must be >= 1, got 0",
    ),
    (
        ["train", "forward", "--model", "deconv", "--data", "{store}", "--minutes", "inf", "-o", "{o}/r"],
        "--minutes must be a finite number > 0, got inf",
    ),
    (
        ["train", "forward", "--model", "deconv", "--data", "{store}", "--weight-decay", "-1", "-o", "{o}/r"],
        "--weight-decay must be a finite number >= 0",
    ),
    (
        ["train", "forward", "--model", "knnflow", "--k", "0", "--data", "{store}", "-o", "{o}/r"],
        r"--k must be in \[1, 10\], got 0",
    ),
    (
        ["train", "forward", "--model", "knnflow", "--k", "11", "--data", "{store}", "-o", "{o}/r"],
        r"--k must be in \[1, 10\], got 11",
    ),
    (
        ["train", "forward", "--model", "gan", "--data", "{store}", "--gan-l2", "nan", "-o", "{o}/r"],
        "--gan-l2 must be a finite number >= 0, got nan",
    ),
    (
        ["train", "forward", "--model", "deconv", "--data", "{o}/none.h5", "-o", "{o}/r"],
        "dataset .*none.h5' does not exist",
    ),
    (["train", "forward", "--model", "knnflow", "--data", "{no_reference}", "-o", "{o}/r"], "has no split 'reference'"),
    (["train", "forward", "--model", "deconv", "--data", "{wrong_shape}", "-o", "{o}/r"], "images must be uint8"),
    # train inverse
    (
        ["train", "inverse", "--data", "{store}", "--dropout", "1.5", "-o", "{o}/r"],
        r"dropout must be in \[0, 1\), got 1.5",
    ),
    (["train", "inverse", "--data", "{store}", "--train-splits", "nope", "-o", "{o}/r"], "has no split 'nope'"),
    (["train", "inverse", "--data", "{store}", "--device", "cuda:7", "-o", "{o}/r"], "this torch has no CUDA device"),
    (["train", "inverse", "--data", "{store}", "--resume", "-o", "{o}/r"], "has no checkpoint.pt to resume"),
    (["train", "inverse", "--data", "{store}", "--device", "meta", "-o", "{o}/r"], "perceptcore runs on cpu or cuda"),
    # eval
    (
        ["eval", "forward", "{o}/none", "--data", "{store}", "-o", "{o}/e"],
        "none' is not a run folder: it has no config.json",
    ),
    (["eval", "inverse", "{knn}", "--data", "{store}", "-o", "{o}/e"], "not an inverse model"),
    (["eval", "forward", "{knn}", "--data", "{store}", "--split", "nope", "-o", "{o}/e"], "has no split 'nope'"),
    (["eval", "inverse", "{inv}", "--data", "{three_joints}", "-o", "{o}/e"], r"states must be float \[160, 4\]"),
    # predict
    (
        ["predict", "{knn}", "--states", "{d}/states_nan.csv", "-o", "{o}/p.mp4"],
        "line 2: lbr_iiwa_joint_2 is NaN or infinite",
    ),
    (["predict", "{knn}", "--states", "{d}/states_bom.csv", "-o", "{o}/p.mp4"], "has no column 'lbr_iiwa_joint_2'"),
    (
        ["predict", "{knn}", "--data", "{store}", "--trajectory", "0", "--fps", "nan", "-o", "{o}/p.mp4"],
        "--fps must be a finite number > 0, got nan",
    ),
    (
        ["predict", "{knn}", "--data", "{store}", "--trajectory", "0", "--fps", "-1", "-o", "{o}/p.mp4"],
        "--fps must be a finite number > 0, got -1",
    ),
    (["predict", "{knn}", "--data", "{store}", "--trajectory", "0", "-o", "{o}/p.avi"], "name it .mp4"),
    (["predict", "{knn}", "--data", "{store}", "-o", "{o}/p.mp4"], "--data needs --trajectory ID"),
    (
        ["predict", "{knn}", "--data", "{store}", "--trajectory", "0", "-o", "{o}/missing/p.mp4"],
        "output folder .*missing' does not exist",
    ),
    # export
    (["export", "--forward", "{nn}", "-o", "{o}/m.pcm"], "is 1-NN, which is piecewise constant"),
    (
        ["export", "--inverse", "{inv}", "--gamma", "nan", "-o", "{o}/m.pcm"],
        "--gamma must be a finite number > 0, got nan",
    ),
    (["export", "--inverse", "{inv}", "--rank", "-1", "-o", "{o}/m.pcm"], "--rank must be >= 0, got -1"),
    (["export", "--inverse", "{inv}", "-o", "{o}/missing/m.pcm"], "output folder .*missing' does not exist"),
    (["export", "--forward", "{inv}", "-o", "{o}/m.pcm"], "is a 'inverse' run, not a forward model"),
    (
        ["export", "--forward", "{knn}", "--forward", "{knn}", "-o", "{o}/m.pcm"],
        "two forward runs learnt camera camera: .*knn' and .*knn'",
    ),
    # reproduce and demo
    (["reproduce", "--stages", "plots", "-o", "{o}/r"], "unknown stage 'plots'"),
    (["reproduce", "--preset", "tiny", "-o", "{d}"], "is not empty and was not made by perceptcore reproduce"),
    (["demo", "--size", "20", "-o", "{o}/demo"], "--size must be a power of two >= 16, got 20"),
    (["demo", "--minutes", "nan", "-o", "{o}/demo"], "--minutes must be a finite number > 0, got nan"),
    (["demo", "--track-frames", "1", "-o", "{o}/demo"], "--track-frames must be >= 2, got 1"),
]


def tree(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.mark.parametrize(("args", "message"), CASES, ids=[f"{c[0][0]}-{i}" for i, c in enumerate(CASES)])
def test_bad_input(tmp_path, inputs, capsys, args, message):
    inputs_before = tree(inputs["d"])
    filled = [a.format(o=tmp_path, **inputs) for a in args]
    assert main(filled) == 1
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert "Traceback" not in err and len(lines) == 1, err
    assert lines[0].startswith("perceptcore: error: ") and re.search(message, lines[0]), lines[0]
    assert tree(tmp_path) == [], "nothing is left behind"
    assert tree(inputs["d"]) == inputs_before, "the inputs are untouched"


def test_enough_cases():
    assert len(CASES) >= 60


def test_a_states_csv_with_a_byte_order_mark_is_read(tmp_path, inputs):
    names = json.loads((inputs["knn"] / "config.json").read_text())["joint_names"]
    csv = tmp_path / "bom.csv"
    csv.write_bytes(("\ufeff" + ",".join(names) + "\n" + "0,0,0,0\n0.1,0,0,0\n").encode())
    assert main(["predict", str(inputs["knn"]), "--states", str(csv), "-o", str(tmp_path / "p.mp4")]) == 0
