"""perceptcore align: the estimator on a log whose lag is known, and the command on a store."""

import json

import numpy as np
import pytest

from perceptcore.cli import main
from perceptcore.commands.align import estimate_offset, lag_costs, refine, trajectories

FPS = 30.0


def test_the_estimator_finds_a_known_lag_within_a_tenth_of_a_frame():
    # Joints that move smoothly; each frame shows the log as it was 2.5 frames earlier, as an
    # inverse model would read it, with noise.
    rng = np.random.default_rng(0)
    lag = 2.5 / FPS
    times, states, trajectory, shown = [], [], [], []
    for ident in range(6):
        t = np.arange(150) / FPS
        phase, speed = rng.uniform(0, 2 * np.pi, 3), rng.uniform(1, 3, 3)
        times.append(t)
        states.append(np.sin(speed * t[:, None] + phase))
        shown.append(np.sin(speed * (t - lag)[:, None] + phase) + rng.normal(0, 0.01, (len(t), 3)))
        trajectory.append(np.full(len(t), ident))
    times, states, trajectory, shown = map(np.concatenate, (times, states, trajectory, shown))
    parts = trajectories(times, states, trajectory, 0.3)
    assert len(parts) == 6
    lags = np.arange(-36, 37) * 0.25 / FPS
    sums, counts = lag_costs(parts, lags, lambda rows, at: ((shown[rows] - at) ** 2).sum(1), progress=False)
    result = estimate_offset(sums, counts, lags, bootstrap=50, seed=0)
    assert abs(result["offset_s"] - lag) < 0.1 / FPS, result["offset_s"] * FPS
    assert 0 < result["std_s"] < 0.1 / FPS
    assert refine(np.arange(5.0), np.array([4.0, 1.0, 0.0, 1.0, 4.0])) == 2.0
    assert refine(np.arange(3.0), np.array([0.0, 1.0, 4.0])) == 0.0, "a minimum at the grid's edge stays there"


@pytest.fixture(scope="module")
def smooth_model(tmp_path_factory):
    """A smooth arm4 store (5 trajectories) and an inverse-only model file trained on it."""
    from perceptcore.data import sim

    folder = tmp_path_factory.mktemp("align")
    store = sim.generate(
        folder / "smooth.h5",
        scene="arm4",
        mode="smooth",
        trajectories=5,
        frames=40,
        image_size=32,
        seed=3,
        progress=False,
        splits="reference=1,train=2,val=1,test=1",
        max_speed=60,
    )
    common = ["--data", str(store), "--device", "cpu", "--batch-size", "16", "--epochs", "2"]
    assert main(["train", "inverse", *common, "-o", str(folder / "inv")]) == 0
    assert main(["export", "--inverse", str(folder / "inv"), "-o", str(folder / "inv.pcm")]) == 0
    return store, folder / "inv.pcm"


def test_align_writes_the_offset_and_its_cost_curve(tmp_path, smooth_model, capsys):
    store, model = smooth_model
    out = tmp_path / "align"
    assert (
        main(["align", str(model), "--data", str(store), "--split", "train", "--max-lag", "0.2", "-o", str(out)]) == 0
    )
    printed = capsys.readouterr().out
    assert "frames lag the joint log by" in printed and "--time-offset" in printed
    result = json.loads((out / "align.json").read_text())
    assert abs(result["offset_s"]) <= 0.2 and result["trajectories"] == 2 and result["fps"] == FPS
    assert len(result["cost"]) == len(result["lags_s"]) == 2 * round(0.2 * FPS * 4) + 1
    assert (out / "align.md").is_file() and (out / "align.png").stat().st_size > 1000


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--using", "forward"], "--using forward needs a forward model"),
        (["--max-lag", "2"], "no trajectory of split 'test' .* is longer than twice --max-lag"),
        (["--max-lag", "0"], r"--max-lag must be in \(0, 5\] seconds"),
        (["--split", "nosuch"], "has no split 'nosuch'"),
    ],
)
def test_bad_input(tmp_path, smooth_model, failing_cli, args, message):
    import re

    store, model = smooth_model
    code, err = failing_cli(["align", str(model), "--data", str(store), *args, "-o", str(tmp_path / "out")])
    assert code == 1 and re.search(message, err), err
    assert not (tmp_path / "out").exists()
