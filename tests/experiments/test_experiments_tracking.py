"""The inverse model, the tracking experiment and the occlusion experiment through the CLI, on
tiny datasets."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from perceptcore.cli import main
from perceptcore.models import load_model


def _train(tmp, data, what, *extra, name):
    run = tmp / name
    extra = extra if "--batch-size" in extra else ("--batch-size", "16", *extra)
    assert main(["train", what, "--data", str(data), "--device", "cpu", "-o", str(run), *extra]) == 0
    return run


@pytest.fixture(scope="module")
def runs(tmp_path_factory, tiny_arm4):
    tmp = tmp_path_factory.mktemp("runs")
    return {
        "inverse": _train(tmp, tiny_arm4, "inverse", "--epochs", "3", name="inverse"),
        "knn2": _train(tmp, tiny_arm4, "forward", "--model", "knnflow", "--k", "2", "--epochs", "1", name="knn2"),
        "deconv": _train(tmp, tiny_arm4, "forward", "--model", "deconv", "--epochs", "1", name="deconv"),
        "nn": _train(tmp, tiny_arm4, "forward", "--model", "nn", name="nn"),
    }


@pytest.fixture(scope="module")
def smooth(tmp_path_factory):
    from perceptcore.data import sim

    path = tmp_path_factory.mktemp("smooth") / "smooth.h5"
    return sim.generate(
        path,
        scene="arm4",
        mode="smooth",
        trajectories=2,
        frames=8,
        image_size=32,
        seed=2,
        progress=False,
        splits="test=1.0",
    )


@pytest.fixture(scope="module")
def occluder(tmp_path_factory):
    from perceptcore.data import sim

    path = tmp_path_factory.mktemp("occluder") / "occluder.h5"
    return sim.generate(
        path,
        scene="arm4",
        occluder=True,
        n=120,
        image_size=32,
        seed=4,
        progress=False,
        splits="reference=0.5,train=0.3,val=0.1,test=0.1",
    )


def test_inverse_run_folder_and_evaluation(tmp_path, runs, tiny_arm4, capsys):
    config = json.loads((runs["inverse"] / "config.json").read_text())
    assert config["kind"] == "inverse" and config["train_splits"] == "train,reference"
    assert [h["epoch"] for h in config["history"]] == [1, 2, 3]
    assert all(len(h["val_rmse_deg"]) == 4 for h in config["history"])
    torch.load(runs["inverse"] / "weights.pt", weights_only=True)
    model = load_model(runs["inverse"], kind="inverse").model
    again = load_model(runs["inverse"], kind=None).model
    images = torch.rand(3, 3, 32, 32)
    assert torch.equal(model.predict(images), again.predict(images)), "the checkpoint round trip is exact"
    assert main(["eval", "inverse", str(runs["inverse"]), "--data", str(tiny_arm4), "-o", str(tmp_path / "e")]) == 0
    table = json.loads((tmp_path / "e" / "table.json").read_text())
    assert table["frames"] == 16 and len(table["rmse_deg"]) == 4 and all(np.isfinite(table["rmse_deg"]))
    assert "| INVERSE |" in capsys.readouterr().out and (tmp_path / "e" / "table.md").is_file()


def test_evaluations_and_export_read_the_frames_from_the_store_when_memory_is_short(
    tmp_path, runs, tiny_arm4, monkeypatch
):
    """Half the memory available (``auto``) is the most the references and the scored split's
    frames may take; with 2 bytes available they are read from the store, to the same figures."""
    import h5py

    from perceptcore import settings
    from perceptcore.commands.eval_forward import evaluate_forward
    from perceptcore.training.inverse import evaluate_inverse

    def evaluate(folder):
        folder.mkdir()
        forward = evaluate_forward([runs["knn2"], runs["nn"]], tiny_arm4, folder / "forward", progress=False)
        inverse = evaluate_inverse(runs["inverse"], tiny_arm4, folder / "inverse")
        assert main(["--quiet", "export", "--forward", str(runs["knn2"]), "-o", str(folder / "m.pcm")]) == 0
        with h5py.File(folder / "m.pcm") as f:
            return forward["rows"], inverse["rmse_deg"], f["forward/references/images"][()]

    held = evaluate(tmp_path / "held")
    monkeypatch.setattr(settings, "_available_memory", lambda: 2)
    assert load_model(runs["knn2"]).model.references.paged
    paged = evaluate(tmp_path / "paged")
    assert paged[0] == held[0] and paged[1] == held[1] and np.array_equal(paged[2], held[2])


@pytest.mark.parametrize(("precision", "epochs"), [("fp32", 25), ("bf16", 14)])
def test_inverse_training_lowers_the_loss(tmp_path, tiny_arm4, precision, epochs):
    # bf16 gets fewer epochs: a CPU without bfloat16 instructions emulates it at a fifth of the
    # speed. Both reach 0.7 of the first epoch's loss by epoch 9 to 12 (0.55 at epoch 14).
    run = _train(
        tmp_path,
        tiny_arm4,
        "inverse",
        "--epochs",
        str(epochs),
        "--batch-size",
        "32",
        "--lr",
        "3e-3",
        "--dropout",
        "0",
        "--train-splits",
        "train",
        "--precision",
        precision,
        name="inv",
    )
    config = json.loads((run / "config.json").read_text())
    assert config["train"]["precision"] == precision
    history = config["history"]
    assert history[-1]["train_loss"] < 0.7 * history[0]["train_loss"]


def test_track_writes_tables_and_plots(tmp_path, runs, smooth, capsys):
    out = tmp_path / "track"
    assert (
        main(
            [
                "eval",
                "tracking",
                "--inverse",
                str(runs["inverse"]),
                "--forward",
                str(runs["knn2"]),
                "--forward",
                str(runs["deconv"]),
                "--data",
                str(smooth),
                "--trajectory",
                "1",
                "--offsets",
                "10",
                "--rank",
                "4",
                "--blur",
                "0,1",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    results = json.loads((out / "results.json").read_text())
    assert results["blur_px"] == [0, 1]
    assert results["bounded"] is True
    calibration = results["noise_calibration"]
    assert [c["forward"] for c in calibration] == [
        "2-NN-FLOW+paint",
        "2-NN-FLOW+paint, blur 1px",
        "DECONV",
        "DECONV, blur 1px",
    ]
    assert all(c["calibrated"] and c["alpha"] > 0 and len(c["truth_step_rms_deg"]) == 4 for c in calibration)
    labels = [r["label"] for r in results["runs"]]
    assert labels == [
        "INVERSE",
        "EKF(2-NN-FLOW+paint) +10°",
        "HYBRID(2-NN-FLOW+paint)",
        "EKF(2-NN-FLOW+paint, blur 1px) +10°",
        "HYBRID(2-NN-FLOW+paint, blur 1px)",
        "EKF(DECONV) +10°",
        "HYBRID(DECONV)",
        "EKF(DECONV, blur 1px) +10°",
        "HYBRID(DECONV, blur 1px)",
    ]
    for r in results["runs"]:
        assert r["trajectory"] == 1 and r["frames"] == 8 and r["fps"] > 0 and len(r["rmse_deg"]) == 4
        assert r["diverged"] or all(np.isfinite(r["rmse_deg"]))
    printed = capsys.readouterr().out
    assert "| EKF(DECONV) +10° |" in printed and (out / "results.md").read_text() in printed
    plots = sorted(p.name for p in out.glob("*.png"))
    assert len(plots) == 9 and {
        "trajectory1_ekf_2nnflowpaint_10deg.png",
        "trajectory1_ekf_deconv_blur1px_10deg.png",
    } <= set(plots)
    image = cv2.imread(str(out / plots[0]))
    assert image is not None and image.shape[0] > 300 and image.std() > 10


def test_occlusion_experiment_scores_against_the_simulator(tmp_path, occluder, capsys):
    run = _train(tmp_path, occluder, "forward", "--model", "knnflow", "--epochs", "1", name="knn1")
    out = tmp_path / "occ"
    assert main(["occlusion", "--forward", str(run), "--data", str(occluder), "--pairs", "6", "-o", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["pairs"] == 6 and len(results["tuning_on_val"]) == 40  # 10 thresholds x slack 0, 1 x 2 samplings
    best = max(results["tuning_on_val"], key=lambda s: s["iou"])
    chosen = ("threshold_px", "slack_px", "sampling")
    assert [results[k] for k in chosen] == [best[k] for k in chosen]
    test = results["test"]
    assert all(0 <= test[k] <= 1 for k in ("precision", "recall", "iou"))
    assert test["true_occluded_pixels"] > 0, "some robot pixels of these pairs are hidden at x2"
    oracle = results["true_flow_test"]
    assert oracle["true_occluded_pixels"] == test["true_occluded_pixels"] and 0 <= oracle["iou"] <= 1
    grid = cv2.imread(str(out / "occlusion.png"))
    assert grid is not None and grid.shape[0] == 4 * (4 * 34)  # o1, o2, predicted, truth; 4x scaled tiles
    printed = capsys.readouterr().out
    assert "precision | recall | IoU" in printed and "on the simulator's true flows" in printed


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ["eval", "tracking", "--inverse", "{inverse}", "--forward", "{nn}", "--data", "{smooth}", "-o", "{tmp}/t"],
            "piecewise constant",
        ),
        (
            [
                "eval",
                "tracking",
                "--inverse",
                "{inverse}",
                "--forward",
                "{knn2}",
                "--data",
                "{smooth}",
                "--trajectory",
                "9",
                "-o",
                "{tmp}/t",
            ],
            "has no trajectory 9",
        ),
        (
            ["eval", "tracking", "--inverse", "{knn2}", "--forward", "{knn2}", "--data", "{smooth}", "-o", "{tmp}/t"],
            "not an inverse model",
        ),
        (
            [
                "eval",
                "tracking",
                "--inverse",
                "{inverse}",
                "--forward",
                "{knn2}",
                "--data",
                "{smooth}",
                "--iterations",
                "0",
                "-o",
                "{tmp}/t",
            ],
            "iterations must be >= 1",
        ),
        (
            [
                "eval",
                "tracking",
                "--inverse",
                "{inverse}",
                "--forward",
                "{knn2}",
                "--data",
                "{smooth}",
                "--blur",
                "1,-1",
                "-o",
                "{tmp}/t",
            ],
            "blur must be >= 0",
        ),
        (
            ["eval", "inverse", "{knn2}", "--data", "{smooth}", "--split", "test", "-o", "{tmp}/e"],
            "not an inverse model",
        ),
        (["occlusion", "--forward", "{deconv}", "--data", "{smooth}", "-o", "{tmp}/o"], "needs a k-NN-FLOW"),
        (
            ["occlusion", "--forward", "{knn2}", "--data", "{smooth}", "--pairs", "0", "-o", "{tmp}/o"],
            "--pairs must be",
        ),
        (
            ["occlusion", "--forward", "{knn2}", "--data", "{smooth}", "--slack", "-1", "-o", "{tmp}/o"],
            "--slack must be",
        ),
        (["train", "inverse", "--data", "{smooth}", "-o", "{tmp}/r"], "has no split 'train'"),
    ],
)
def test_bad_input(tmp_path, runs, smooth, error_line, leftovers, args, message):
    filled = [a.format(tmp=tmp_path, smooth=smooth, **runs) for a in args]
    assert main(filled) == 1
    assert re.search(message, error_line())
    assert leftovers(tmp_path) == []


def test_models_and_data_of_other_robots_are_rejected(tmp_path, runs, capsys):
    from perceptcore.data import sim

    dual = sim.generate(
        tmp_path / "dual6.h5", scene="dual6", mode="smooth", trajectories=1, frames=4, image_size=32, progress=False
    )
    assert (
        main(
            [
                "eval",
                "tracking",
                "--inverse",
                str(runs["inverse"]),
                "--forward",
                str(runs["knn2"]),
                "--data",
                str(dual),
                "-o",
                str(tmp_path / "t"),
            ]
        )
        == 1
    )
    assert "has 6 joints and 32px images; the models take 4 joints" in capsys.readouterr().err
    assert (
        main(
            [
                "eval",
                "inverse",
                str(runs["inverse"]),
                "--data",
                str(dual),
                "--split",
                "train",
                "-o",
                str(tmp_path / "e"),
            ]
        )
        == 1
    )
    assert "takes 32px images of 4 joints" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dual6.h5"]


def test_inverse_ddp_with_two_cpu_processes(tmp_path, tiny_arm4):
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
            "inverse",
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
    assert config["kind"] == "inverse" and config["epoch"] == 1
    assert done.stdout.count("wrote ") == 1, "only rank 0 reports and writes"
