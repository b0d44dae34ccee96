"""Checkpoints as one unit: training killed with SIGKILL at random moments always leaves a
checkpoint whose weights, optimiser state and config come from the same step, and --resume
continues from it."""

import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import torch

PERCEPTCORE = str(Path(sys.executable).with_name("perceptcore"))
KILLS = 5  # each start of the CLI costs seconds; the kill moments spread over several epochs


def consistent(run: Path, at_least: int) -> int:
    checkpoint = torch.load(run / "checkpoint.pt", weights_only=True)
    config = checkpoint["config"]
    assert config["epoch"] == len(config["history"]) == config["history"][-1]["epoch"] >= at_least
    steps = config["step"]
    # Batch norm counts the training batches it has seen, Adam the steps it has taken: both must
    # be the config's step count if all three were saved at the same moment.
    tracked = [int(v) for k, v in checkpoint["weights"].items() if k.endswith("num_batches_tracked")]
    assert tracked and set(tracked) == {steps}
    assert {int(state["step"]) for state in checkpoint["optimizers"]["model"]["state"].values()} == {steps}
    return config["epoch"]


def test_sigkill_at_random_moments_leaves_a_checkpoint_that_resumes(tmp_path, tiny_arm4):
    run = tmp_path / "run"
    rng = random.Random(0)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    train = [
        PERCEPTCORE,
        "train",
        "inverse",
        "--data",
        str(tiny_arm4),
        "--batch-size",
        "64",
        "--device",
        "cpu",
        "-o",
        str(run),
    ]
    epoch = 0
    for _ in range(KILLS):
        resume = ["--resume"] if (run / "checkpoint.pt").exists() else []
        process = subprocess.Popen(
            [*train, "--epochs", "10000", *resume],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            env=env,
        )
        try:
            assert "epoch" in process.stdout.readline(), "an epoch ended"
            time.sleep(rng.uniform(0.0, 1.0))
        finally:
            process.kill()
            process.wait()
            process.stdout.close()
        if (run / "checkpoint.pt").exists():
            epoch = consistent(run, epoch)
    assert epoch > 0
    done = subprocess.run([*train, "--epochs", "1", "--resume"], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert consistent(run, epoch + 1) == epoch + 1
    assert json.loads((run / "config.json").read_text())["epoch"] == epoch + 1
    assert sorted(p.name for p in run.iterdir()) == [".lock", "checkpoint.pt", "config.json", "weights.pt"]
