"""Ctrl-C (SIGINT to the whole process group, as a terminal sends it) and SIGTERM (to the command
alone, as `kill` sends it) at random moments: the command exits within seconds with one line, no
traceback, and leaves no file behind."""

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

PERCEPTCORE = str(Path(sys.executable).with_name("perceptcore"))
EXIT_WITHIN = 20  # seconds


def interrupt(args, folder, signum, delay, started_marker):
    """Starts the command, waits until ``started_marker`` is on its stderr, then ``delay``
    seconds, sends the signal; returns (exit status, stderr)."""
    process = subprocess.Popen(
        [PERCEPTCORE, *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    err = ""
    try:
        while started_marker not in err:
            chunk = process.stderr.read(1)
            assert chunk, f"the command ended before {started_marker!r}: {err[-2000:]}"
            err += chunk
        time.sleep(delay)
        if signum == signal.SIGINT:
            os.killpg(process.pid, signal.SIGINT)
        else:
            process.send_signal(signum)
        stopped = time.monotonic()
        rest = process.communicate(timeout=EXIT_WITHIN)[1]
        assert time.monotonic() - stopped < EXIT_WITHIN
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
        pytest.fail(f"{args[0]} did not exit within {EXIT_WITHIN} s of signal {signum}")
    return process.returncode, err + rest


def check(code, err, signum, folder, allowed=()):
    if code == 0:  # the signal came after the work was done
        return
    assert code == 128 + signum, err[-2000:]
    assert "Traceback" not in err and err.strip().splitlines()[-1] in (
        "perceptcore: interrupted",
        "perceptcore: terminated",
    )
    assert sorted(p.name for p in folder.iterdir() if p.name not in allowed) == [], "nothing is left behind"


@pytest.mark.parametrize("signum", [signal.SIGINT] * 3 + [signal.SIGTERM] * 3)
def test_a_two_worker_render_stops(tmp_path, signum):
    rng = random.Random(len(list(tmp_path.parent.iterdir())))
    out = tmp_path / "out"
    out.mkdir()
    args = ["data", "generate", "--n", "4000", "--size", "32", "--workers", "2", "-o", str(out / "arm4.h5")]
    code, err = interrupt(args, out, signum, rng.uniform(0.0, 1.5), "render arm4")
    check(code, err, signum, out)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_training_stops(tmp_path, tiny_arm4, signum):
    out = tmp_path / "out"
    out.mkdir()
    args = ["train", "inverse", "--data", str(tiny_arm4), "--epochs", "1000", "--device", "cpu", "-o", str(out / "run")]
    code, err = interrupt(args, out, signum, random.Random(signum).uniform(0.0, 0.5), "INVERSE epoch 2")
    assert code == 128 + signum and "Traceback" not in err
    # The run folder keeps its last whole checkpoint, to resume from.
    assert sorted(p.name for p in (out / "run").iterdir()) == [".lock", "checkpoint.pt", "config.json", "weights.pt"]


@pytest.fixture(scope="module")
def runs_and_footage(tmp_path_factory, tiny_arm4):
    """Tiny runs, their model file and a 600-frame video to track."""
    import numpy as np

    from perceptcore.cli import main
    from perceptcore.commands.figures import H264Writer

    d = tmp_path_factory.mktemp("signals")
    common = ["--data", str(tiny_arm4), "--device", "cpu", "--epochs", "1", "--batch-size", "16"]
    assert main(["train", "forward", "--model", "knnflow", *common, "-o", str(d / "knn")]) == 0
    assert main(["train", "inverse", *common, "-o", str(d / "inv")]) == 0
    assert main(["export", "--forward", str(d / "knn"), "--inverse", str(d / "inv"), "-o", str(d / "m.pcm")]) == 0
    rng = np.random.default_rng(0)
    with H264Writer(d / "v.mp4", 30.0) as writer:
        for _ in range(600):
            writer.write(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
    return d


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_track_stops(tmp_path, runs_and_footage, signum):
    d = runs_and_footage
    code, err = interrupt(
        ["track", str(d / "m.pcm"), str(d / "v.mp4"), "-o", str(tmp_path / "t")],
        tmp_path,
        signum,
        random.Random(signum).uniform(0.0, 1.0),
        "track:",
    )
    check(code, err, signum, tmp_path)
    assert code == 128 + signum, "600 frames take longer than the signal's delay"


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_export_stops(tmp_path, runs_and_footage, signum):
    d = runs_and_footage
    args = ["export", "--forward", str(d / "knn"), "--inverse", str(d / "inv"), "-o", str(tmp_path / "m.pcm")]
    code, err = interrupt(args, tmp_path, signum, random.Random(signum).uniform(0.0, 0.5), "calibrate pixel noise")
    if (tmp_path / "m.pcm").exists():  # the signal came after the file was in place: it is whole
        import perceptcore

        assert perceptcore.load(tmp_path / "m.pcm").forward is not None
        return
    check(code, err, signum, tmp_path)
