"""The command line's last resorts, as a shell user meets them: an unexpected exception is one
line (``--debug`` shows its traceback), a closed output pipe ends the command quietly, and a run
folder has one writer at a time."""

import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

PERCEPTCORE = str(Path(sys.executable).with_name("perceptcore"))


@pytest.fixture
def store_without_attributes(tmp_path):
    """Valid HDF5 with a store's datasets and schema version but none of its other attributes."""
    path = tmp_path / "bare.h5"
    with h5py.File(path, "w") as f:
        f["images"] = np.zeros((2, 8, 8, 3), np.uint8)
        f["states"] = np.zeros((2, 2), np.float32)
        f["trajectory"] = np.zeros(2, np.int64)
        f["time"] = np.zeros(2)
        f.attrs["schema_version"] = 1
    return path


def run(*args):
    return subprocess.run([PERCEPTCORE, *args], capture_output=True, text=True, timeout=120)


def test_a_store_without_its_attributes_is_one_line(store_without_attributes):
    done = run("data", "info", str(store_without_attributes))
    assert done.returncode == 1 and done.stdout == ""
    assert done.stderr.strip().splitlines() == [
        f"perceptcore: error: dataset {str(store_without_attributes)!r} is "
        "not a valid perceptcore store: it lacks the attribute 'robot', "
        "'joint_names', 'image_size', 'fps', 'source'"
    ]


def test_an_unexpected_error_is_one_line(monkeypatch, capsys):
    from perceptcore import cli

    def broken(args):
        raise RuntimeError("an unforeseen failure")

    monkeypatch.setattr(cli, "_run_export", broken)
    assert cli.main(["export", "-o", "x.pcm"]) == 1
    err = capsys.readouterr().err
    assert err == "perceptcore: error: RuntimeError: an unforeseen failure (--debug shows the traceback)\n"
    with pytest.raises(RuntimeError, match="unforeseen"):
        cli.main(["--debug", "export", "-o", "x.pcm"])
    monkeypatch.setenv("PERCEPTCORE_DEBUG", "1")
    with pytest.raises(RuntimeError, match="unforeseen"):
        cli.main(["export", "-o", "x.pcm"])


def test_a_closed_pipe_ends_quietly(tiny_arm4):
    # `true` leaves before perceptcore has imported torch: every write meets a closed pipe.
    done = subprocess.run(
        f"{PERCEPTCORE} data info {tiny_arm4} | true; echo $PIPESTATUS",
        shell=True,
        capture_output=True,
        text=True,
        timeout=120,
        executable="/bin/bash",
    )
    assert done.stderr == ""
    assert done.stdout.split() == ["141"], "SIGPIPE's status, as a Unix tool's"


def test_a_run_folder_has_one_writer(tmp_path, tiny_arm4, error_line):
    from perceptcore._io import FolderInUse, folder_lock
    from perceptcore.cli import main

    run_dir = tmp_path / "run"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from perceptcore._io import folder_lock\n"
            f"with folder_lock({str(run_dir)!r}):\n    print('held', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(FolderInUse, match=f"is in use by process {holder.pid}"):
            with folder_lock(run_dir):
                pass
        args = ["train", "inverse", "--data", str(tiny_arm4), "--epochs", "1", "--device", "cpu", "-o", str(run_dir)]
        assert main(args) == 1
        assert error_line().endswith(f"is in use by process {holder.pid}")
    finally:
        holder.kill()  # as kill -9 would: the system releases the lock
        holder.wait()
        holder.stdout.close()
    with folder_lock(run_dir):
        assert (run_dir / ".lock").read_text() == str(os.getpid())


def test_version():
    import perceptcore

    done = run("--version")
    assert done.returncode == 0 and done.stdout.strip() == f"perceptcore {perceptcore.__version__}"


@pytest.mark.parametrize(
    "flags, progress, bars",
    [([], None, False), ([], "always", True), (["--quiet"], "always", False)],
)
def test_progress_bars_on_a_terminal_or_when_asked(tmp_path, flags, progress, bars):
    # stderr here is a pipe, not a terminal: no bars unless asked for; --quiet wins; results on stdout.
    env = {k: v for k, v in os.environ.items() if k != "PERCEPTCORE_PROGRESS"}
    if progress is not None:
        env["PERCEPTCORE_PROGRESS"] = progress
    done = subprocess.run(
        [PERCEPTCORE, *flags, "data", "generate", "--n", "8", "--size", "16", "-o", str(tmp_path / "d.h5")],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert done.returncode == 0, done.stderr
    assert ("render arm4 uniform" in done.stderr) == bars, done.stderr
    assert "wrote" in done.stdout and "wrote" not in done.stderr
