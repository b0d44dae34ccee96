"""Training, evaluation and prediction of forward models through the CLI, on a tiny dataset."""

import json
import math
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
import torch

from perceptcore.cli import main
from perceptcore.models import load_model


def _train(tmp_path, data, model, *extra, name=None):
    run = tmp_path / (name or model)
    args = [
        "train",
        "forward",
        "--model",
        model,
        "--data",
        str(data),
        "--epochs",
        "1",
        "--batch-size",
        "16",
        "--device",
        "cpu",
        "-o",
        str(run),
        *extra,
    ]
    assert main(args) == 0
    return run


@pytest.fixture(scope="module")
def runs(tmp_path_factory, tiny_arm4):
    tmp = tmp_path_factory.mktemp("runs")
    return {
        "knn2": _train(tmp, tiny_arm4, "knnflow", "--k", "2", name="knn2"),
        "deconv": _train(tmp, tiny_arm4, "deconv"),
        "gan": _train(tmp, tiny_arm4, "gan"),
        "nn": _train(tmp, tiny_arm4, "nn"),
    }


def test_run_folder_loads_with_weights_only(runs):
    for run in runs.values():
        config = json.loads((run / "config.json").read_text())
        assert config["kind"] == "forward" and config["history"]
        torch.load(run / "weights.pt", weights_only=True)
        loaded = load_model(run)
        assert loaded.model.predict(torch.zeros(2, 4)).shape == (2, 3, 32, 32)
        assert loaded.config.name == config["name"] and loaded.config.train.seed == config["train"]["seed"]
    assert json.loads((runs["knn2"] / "config.json").read_text())["name"] == "2-NN-FLOW+paint"
    assert json.loads((runs["gan"] / "config.json").read_text())["model"]["l2"] == 1e5


def test_resume_continues_the_epoch_count(tmp_path, tiny_arm4):
    run = _train(tmp_path, tiny_arm4, "knnflow")
    before = torch.load(run / "weights.pt", weights_only=True)
    _train(tmp_path, tiny_arm4, "knnflow", "--resume")
    config = json.loads((run / "config.json").read_text())
    assert config["epoch"] == 2 and [h["epoch"] for h in config["history"]] == [1, 2]
    after = torch.load(run / "weights.pt", weights_only=True)
    assert any(not torch.equal(before[k], after[k]) for k in before)


def test_widths_override_the_preset(tmp_path, tiny_arm4):
    run = _train(tmp_path, tiny_arm4, "deconv", "--fc", "16,16", "--bottleneck", "8", "--channels", "8,4")
    trunk = json.loads((run / "config.json").read_text())["model"]["trunk"]
    assert trunk == {"image_size": [32, 32], "fc": [16, 16], "bottleneck": 8, "channels": [8, 4]}
    model = load_model(run).model
    assert model.painter.trunk.head.in_channels == 4


def test_refuses_to_overwrite_a_run(tmp_path, tiny_arm4, capsys):
    _train(tmp_path, tiny_arm4, "deconv")
    assert (
        main(
            [
                "train",
                "forward",
                "--model",
                "deconv",
                "--data",
                str(tiny_arm4),
                "--epochs",
                "1",
                "-o",
                str(tmp_path / "deconv"),
            ]
        )
        == 1
    )
    assert "already holds a run; pass --resume" in capsys.readouterr().err


def test_training_lowers_the_loss(tmp_path, tiny_arm4):
    # DECONV starts at the mean training image; on 64 training frames it learns them (and
    # over-fits: what it learns of unseen poses is tested on the box arm below).
    run = _train(tmp_path, tiny_arm4, "deconv", "--epochs", "20", "--lr", "3e-3")
    history = json.loads((run / "config.json").read_text())["history"]
    assert history[-1]["train_loss"] < 0.5 * history[0]["train_loss"]


def test_reference_frames_as_targets_draw_references_of_other_trajectories(tmp_path, tiny_arm4):
    from perceptcore.data import open as open_dataset
    from perceptcore.models.forward import ReferenceSet
    from perceptcore.training.forward import _candidates
    from perceptcore.training.frames import Split

    refs = ReferenceSet.from_dataset(open_dataset(tiny_arm4, split="reference"))
    targets = Split(tiny_arm4, "train,reference")
    assert len(targets) == len(Split(tiny_arm4, "train")) + len(refs)
    candidates = _candidates(refs, targets, 2)
    eligible = candidates >= 0
    assert eligible.sum(1).min() >= 2
    drawn = refs.trajectory[candidates.clamp_min(0)]
    assert not (drawn == targets.trajectory.unsqueeze(1))[eligible].any()
    run = _train(tmp_path, tiny_arm4, "knnflow", "--k", "2", "--train-splits", "train,reference")
    config = json.loads((run / "config.json").read_text())
    assert config["train_splits"] == "train,reference"


def test_bfloat16_training(tmp_path, tiny_arm4):
    # Mixed precision: the weights stay float32, the models still learn, and the GAN's two
    # networks train under it too.
    deconv = _train(tmp_path, tiny_arm4, "deconv", "--epochs", "20", "--lr", "3e-3", "--precision", "bf16")
    config = json.loads((deconv / "config.json").read_text())
    assert config["train"]["precision"] == "bf16"
    assert config["history"][-1]["train_loss"] < 0.5 * config["history"][0]["train_loss"]
    assert all(
        w.dtype == torch.float32
        for w in torch.load(deconv / "weights.pt", weights_only=True).values()
        if w.is_floating_point()
    )
    for model, extra in (("knnflow", ("--k", "2")), ("gan", ())):
        run = _train(tmp_path, tiny_arm4, model, *extra, "--precision", "bf16")
        history = json.loads((run / "config.json").read_text())["history"]
        assert len(history) == 1 and math.isfinite(history[0]["val_loss"])


def test_unknown_precision_is_refused():
    from perceptcore.models import TrainOptions

    with pytest.raises(ValueError, match="^precision must be one of fp32, bf16, got 'fp16'"):
        TrainOptions(precision="fp16")


def test_eval_writes_tables_and_grid(tmp_path, runs, tiny_arm4, capsys):
    out = tmp_path / "eval"
    assert (
        main(["eval", "forward", *map(str, runs.values()), "--data", str(tiny_arm4), "--device", "cpu", "-o", str(out)])
        == 0
    )
    table = json.loads((out / "table.json").read_text())
    assert [r["model"] for r in table["rows"]] == ["2-NN-FLOW+paint", "DECONV", "GAN", "1-NN"]
    assert all(0 < r["mean_l1"] < r["rms"] < 1 for r in table["rows"])
    assert "| 2-NN-FLOW+paint |" in (out / "table.md").read_text() and "| 1-NN |" in capsys.readouterr().out
    grid = cv2.imread(str(out / "grid.png"))
    assert grid.shape[0] == 5 * 34 * 4, "a row for the ground truth and each of the four models"


def test_metrics_match_a_direct_computation(tmp_path, runs, tiny_arm4):
    import perceptcore.data as data

    test = data.open(tiny_arm4, split="test")
    model = load_model(runs["nn"]).model
    pred = model.predict(test.states).double()
    truth = test.images(range(len(test))).permute(0, 3, 1, 2).double() / 255
    from perceptcore.commands.eval_forward import evaluate_forward

    row = evaluate_forward([runs["nn"]], tiny_arm4, tmp_path, progress=False)["rows"][0]
    assert row["mean_l1"] == pytest.approx(float((pred - truth).abs().mean()))
    assert row["rms"] == pytest.approx(float((pred - truth).pow(2).mean((1, 2, 3)).sqrt().mean()))


def test_predict_video_from_data_and_csv(tmp_path, runs, capsys):
    from perceptcore.data import sim

    smooth = sim.generate(
        tmp_path / "smooth.h5", mode="smooth", trajectories=1, frames=12, image_size=32, progress=False
    )
    out = tmp_path / "pred.mp4"
    assert (
        main(
            [
                "predict",
                str(runs["knn2"]),
                "--data",
                str(smooth),
                "--trajectory",
                "0",
                "--device",
                "cpu",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    assert "12 frames of 2-NN-FLOW+paint beside the recorded images" in capsys.readouterr().out
    video = cv2.VideoCapture(str(out))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 12 and int(video.get(cv2.CAP_PROP_FRAME_WIDTH)) == 64
    ok, gif = cv2.imreadanimation(str(out.with_suffix(".gif")))
    assert ok and len(gif.frames) == 12
    csv = tmp_path / "states.csv"
    csv.write_text(
        "time,lbr_iiwa_joint_1,lbr_iiwa_joint_2,lbr_iiwa_joint_3,lbr_iiwa_joint_4\n0,0,0,0,0\n0.1,0.1,0,0,0\n"
    )
    assert main(["predict", str(runs["deconv"]), "--states", str(csv), "-o", str(tmp_path / "p2.mp4")]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "p2.gif",
        "p2.mp4",
        "pred.gif",
        "pred.mp4",
        "smooth.h5",
        "states.csv",
    ]


@pytest.mark.parametrize(
    "args, message",
    [
        (["predict", "{run}", "--states", "{tmp}/none.csv", "-o", "{tmp}/x.mp4"], "none.csv' does not exist"),
        (["predict", "{run}", "--data", "{data}", "-o", "{tmp}/x.mp4"], "--data needs --trajectory"),
        (["predict", "{run}", "--data", "{data}", "--trajectory", "99999", "-o", "{tmp}/x.mp4"], "no trajectory 99999"),
        (["predict", "{run}", "--data", "{data}", "--trajectory", "0", "-o", "{tmp}/x.avi"], "name it .mp4"),
        (["predict", "{tmp}", "--data", "{data}", "--trajectory", "0", "-o", "{tmp}/x.mp4"], "not a run folder"),
        (["eval", "forward", "{run}", "--data", "{data}", "--split", "nope", "-o", "{tmp}/e"], "has no split 'nope'"),
        (
            ["train", "forward", "--model", "knnflow", "--k", "11", "--data", "{data}", "-o", "{tmp}/r"],
            "--k must be in",
        ),
        (
            ["train", "forward", "--model", "gan", "--gan-l2", "-1", "--data", "{data}", "-o", "{tmp}/r"],
            "--gan-l2 must be a finite number >= 0",
        ),
        (
            [
                "train",
                "forward",
                "--model",
                "deconv",
                "--train-splits",
                "train,nope",
                "--data",
                "{data}",
                "-o",
                "{tmp}/r",
            ],
            "no split 'nope'",
        ),
        (
            ["train", "forward", "--model", "deconv", "--data", "{tmp}/none.h5", "-o", "{tmp}/r"],
            "none.h5' does not exist",
        ),
        (
            ["train", "forward", "--model", "deconv", "--data", "{data}", "--channels", "8", "-o", "{tmp}/r"],
            "needs 2 stage widths",
        ),
        (
            ["train", "forward", "--model", "deconv", "--data", "{data}", "--device", "cuda:7", "-o", "{tmp}/r"],
            "CUDA|cuda",
        ),
    ],
)
def test_bad_input(tmp_path, runs, tiny_arm4, error_line, leftovers, args, message):
    if "cuda:7" in args and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    filled = [a.format(run=runs["nn"], data=tiny_arm4, tmp=tmp_path) for a in args]
    assert main(filled) == 1
    assert re.search(message, error_line())
    assert leftovers(tmp_path) == []


def test_ddp_with_two_cpu_processes(tmp_path, tiny_arm4):
    torchrun = Path(sys.executable).with_name("torchrun")
    run = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [
            str(torchrun),
            "--standalone",
            "--nproc_per_node",
            "2",
            "-m",
            "perceptcore.cli",
            "train",
            "forward",
            "--model",
            "knnflow",
            "--data",
            str(tiny_arm4),
            "--epochs",
            "1",
            "--batch-size",
            "8",
            "--device",
            "cpu",
            "-o",
            str(run),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    config = json.loads((run / "config.json").read_text())
    assert config["epoch"] == 1 and config["history"][0]["samples_per_s"] > 0
    assert done.stdout.count("wrote ") == 1, "only rank 0 reports and writes"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_across_two_nodes_on_the_loopback(tmp_path, tiny_arm4):
    # Two torchrun launches, a node each, meeting at a c10d rendezvous as the guide's nodes do.
    # After each epoch the trainer checks that both processes hold the same parameters, bit for
    # bit (tests/training/test_training_distributed.py shows the check fails when they do not).
    torchrun = Path(sys.executable).with_name("torchrun")
    run = tmp_path / "ddp"
    port = free_port()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    launch = [str(torchrun), "--nnodes", "2", "--nproc-per-node", "1", "--rdzv-backend", "c10d"]
    launch += ["--rdzv-endpoint", f"127.0.0.1:{port}", "--rdzv-id", "loopback", "-m", "perceptcore.cli"]
    train = ["train", "forward", "--model", "knnflow", "--data", str(tiny_arm4), "--epochs", "2"]
    train += ["--batch-size", "8", "--device", "cpu", "-o", str(run)]
    nodes = [
        subprocess.Popen([*launch, *train], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        for _ in range(2)
    ]
    outputs = [node.communicate(timeout=300) for node in nodes]
    for node, (_, err) in zip(nodes, outputs):
        assert node.returncode == 0, err[-3000:]
    config = json.loads((run / "config.json").read_text())
    assert config["epoch"] == 2
    assert sum(out.count("wrote ") for out, _ in outputs) == 1, "only rank 0 reports and writes"


def test_data_with_other_joints_is_rejected(tmp_path, runs, capsys):
    from perceptcore.data import sim

    dual = sim.generate(tmp_path / "dual6.h5", scene="dual6", n=10, image_size=32, progress=False)
    assert (
        main(
            ["eval", "forward", str(runs["deconv"]), "--data", str(dual), "--split", "train", "-o", str(tmp_path / "e")]
        )
        == 1
    )
    assert "models 4 joints at 32px" in capsys.readouterr().err
    assert (
        main(["predict", str(runs["deconv"]), "--data", str(dual), "--trajectory", "0", "-o", str(tmp_path / "p.mp4")])
        == 1
    )
    assert "the run models 4 joints but the states have 6" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dual6.h5"]


def test_tensorboard_needs_its_package(tmp_path, tiny_arm4, capsys):
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        assert (
            main(
                [
                    "train",
                    "forward",
                    "--model",
                    "nn",
                    "--data",
                    str(tiny_arm4),
                    "--tensorboard",
                    "-o",
                    str(tmp_path / "r"),
                ]
            )
            == 1
        )
        assert "pip install tensorboard" in capsys.readouterr().err
    else:
        _train(tmp_path, tiny_arm4, "deconv", "--tensorboard")
        assert any((tmp_path / "deconv" / "tensorboard").iterdir())


@pytest.fixture(scope="module")
def box_arm_store(tmp_path_factory, box_arm):
    from perceptcore.data import sim

    path = tmp_path_factory.mktemp("box_arm") / "box_arm.h5"
    return sim.generate(
        path,
        scene="urdf",
        urdf=str(box_arm),
        joints=["yaw", "elbow", "wrist"],
        n=600,
        image_size=32,
        workers=2,
        progress=False,
    )


@pytest.mark.parametrize("model", ["deconv", "gan"])
def test_painters_learn_a_robot_they_were_not_tuned_for(tmp_path, box_arm_store, model):
    # A painter that collapses to a constant image ends at or above the mean training image's loss.
    run = _train(tmp_path, box_arm_store, model, "--epochs", "6")
    config = json.loads((run / "config.json").read_text())
    baseline = config["baseline"]
    assert baseline["what"] == "the mean training image" and baseline["val_loss"] > 0
    assert config["history"][-1]["val_loss"] < 0.8 * baseline["val_loss"]
    images = load_model(run).model.predict(torch.tensor([[-1.0, 0.5, 0.0], [1.5, -1.0, 2.0]]))
    assert (images[0] - images[1]).abs().amax() > 0.2, "the two poses look alike"


@pytest.mark.parametrize("command", [["forward", "--model", "deconv"], ["inverse"]])
def test_a_model_that_does_not_learn_is_stopped(tmp_path, box_arm_store, command, error_line, leftovers):
    # At a learning rate of 1e-12 nothing moves: after STALL_STEPS steps the loss is still a constant's.
    run = tmp_path / "run"
    code = main(
        [
            "train",
            *command,
            "--data",
            str(box_arm_store),
            "--lr",
            "1e-12",
            "--batch-size",
            "1",
            "--epochs",
            "3",
            "--device",
            "cpu",
            "-o",
            str(run),
        ]
    )
    assert code == 1
    line = error_line()
    what = "the mean training image" if command[0] == "forward" else "the mean training state"
    assert re.search(r"is not learning: after \d+ steps its validation loss", line) and what in line and "--lr" in line
    assert leftovers(run) == [".lock", "checkpoint.pt", "config.json", "weights.pt"], "the epoch before the check stays"
