"""Stores made in shards (--shard I/N), joined by `data merge`, and made on a real local Dask
cluster (--cluster): each equal to the store one process writes."""

from __future__ import annotations

import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch

from perceptcore import cluster, data
from perceptcore.cli import main
from perceptcore.data import shards, sim
from perceptcore.data.shards import Shard
from perceptcore.settings import SettingError

LINEAR = dict(mode="linear", trajectories=5, frames=4, image_size=16, seed=3, progress=False)


@pytest.mark.parametrize("count", [1, 2, 5])
def test_shards_merge_into_the_store_one_process_writes(tmp_path, count, same_store):
    # Distractors, depth and a second camera: every part of a store, and the seeded paths that
    # follow the states.
    settings = dict(LINEAR, distractors=1, depth=True, cameras=2)
    whole = sim.generate(tmp_path / "whole.h5", **settings)
    parts = [sim.generate(tmp_path / f"p{i}.h5", shard=f"{i}/{count}", **settings) for i in range(count)]
    merged = shards.merge(list(reversed(parts)), tmp_path / "merged.h5", progress=False)
    same_store(whole, merged)
    # Each shard is a store of its own: its frames and splits are the whole store's there.
    one = data.open(whole)
    start = 0
    for part in parts:
        store = data.open(part)
        rows = slice(start, start + len(store))
        assert np.array_equal(store.states, one.states[rows])
        for split in one.splits:
            inside = data.open(whole, split=split).indices.numpy()
            inside = inside[(inside >= rows.start) & (inside < rows.stop)] - rows.start
            assert np.array_equal(data.open(part, split=split).indices.numpy(), inside)
        start = rows.stop
    assert start == len(one)


def test_uniform_frames_are_shared_out_by_frame(tmp_path, same_store):
    whole = sim.generate(tmp_path / "whole.h5", n=10, image_size=16, seed=1, progress=False)
    parts = [
        sim.generate(tmp_path / f"p{i}.h5", n=10, image_size=16, seed=1, shard=f"{i}/3", progress=False)
        for i in range(3)
    ]
    assert [len(data.open(p)) for p in parts] == [3, 3, 4]
    same_store(whole, shards.merge(parts, tmp_path / "m.h5", progress=False))


@pytest.mark.parametrize(
    ("text", "message"),
    [("3/3", "0 <= I < N"), ("-1/2", "0 <= I < N"), ("1", "is not I/N"), ("a/b", "is not I/N"), ("0/0", "N >= 1")],
)
def test_a_shard_that_is_no_shard_is_refused(text, message):
    with pytest.raises(SettingError, match=message):
        Shard.parse(text)


def test_a_shard_flag_that_is_no_shard_says_why(tmp_path, failing_cli):
    code, err = failing_cli(["data", "generate", "--shard", "3/2", "-o", str(tmp_path / "p.h5")])
    assert code == 2 and "argument --shard: shard 3/2: I/N needs N >= 1 and 0 <= I < N" in err, err


def test_more_shards_than_trajectories_is_refused(tmp_path, failing_cli, leftovers):
    code, err = failing_cli(
        ["data", "generate", "--mode", "linear", "--trajectories", "2", "--frames", "3", "--size", "16"]
        + ["--shard", "0/3", "-o", str(tmp_path / "p.h5")]
    )
    assert code == 1 and "the work has 2 trajectories, fewer than the 3 shards" in err
    assert leftovers(tmp_path) == []


@pytest.fixture(scope="module")
def three(tmp_path_factory):
    folder = tmp_path_factory.mktemp("three")
    return [sim.generate(folder / f"p{i}.h5", shard=f"{i}/3", **LINEAR) for i in range(3)]


@pytest.mark.parametrize(
    ("pick", "message"),
    [
        (lambda p, other, whole: p[:2], "shard 2/3 is missing"),
        (lambda p, other, whole: [p[0], p[1], p[1], p[2]], "shard 1/3 is given twice"),
        (lambda p, other, whole: [*p, whole], "is a whole store, not a shard"),
        (lambda p, other, whole: [p[0], p[1], other], "is not a part of the same store"),
    ],
)
def test_merge_refuses_parts_that_are_not_one_store(three, tmp_path, failing_cli, leftovers, pick, message):
    other = sim.generate(tmp_path / "other.h5", shard="2/3", **dict(LINEAR, seed=4))
    whole = sim.generate(tmp_path / "whole.h5", **LINEAR)
    out = tmp_path / "out"
    out.mkdir()
    paths = [str(p) for p in pick(three, other, whole)]
    code, err = failing_cli(["data", "merge", *paths, "-o", str(out / "m.h5")])
    assert code == 1 and message in err, err
    assert leftovers(out) == []


def test_merge_cli_prints_the_store(three, tmp_path, capsys):
    assert main(["--quiet", "data", "merge", *map(str, three), "-o", str(tmp_path / "m.h5")]) == 0
    assert "20 frames, 5 trajectories" in capsys.readouterr().out
    assert "shard" not in h5py.File(tmp_path / "m.h5").attrs


def test_generate_on_a_cluster_equals_one_process(scheduler, tmp_path, capsys, same_store):
    argv = ["--quiet", "data", "generate", "--mode", "linear", "--trajectories", "5", "--frames", "4", "--size", "16"]
    assert main([*argv, "--seed", "3", "-o", str(tmp_path / "one.h5")]) == 0
    assert main([*argv, "--seed", "3", "--cluster", scheduler, "--shards", "3", "-o", str(tmp_path / "c.h5")]) == 0
    assert "wrote" in capsys.readouterr().out
    same_store(tmp_path / "one.h5", tmp_path / "c.h5")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.h5", "one.h5"], "the shards' folder is gone"


def test_a_local_cluster_of_two_workers(tmp_path, same_store):
    argv = ["--quiet", "data", "generate", "--n", "6", "--size", "16", "--seed", "2"]
    assert main([*argv, "-o", str(tmp_path / "one.h5")]) == 0
    assert main([*argv, "--cluster", "local", "--workers", "2", "-o", str(tmp_path / "c.h5")]) == 0
    same_store(tmp_path / "one.h5", tmp_path / "c.h5")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--shards", "2"], "--shards needs --cluster"),
        (["--cluster", "local", "--shard", "0/2"], "--shard writes one part by hand"),
        (["--cluster", "tcp://127.0.0.1:9", "--shards", "2"], "cannot reach the Dask scheduler at 'tcp://127.0.0.1:9'"),
    ],
)
def test_cluster_options_that_do_not_fit(tmp_path, failing_cli, leftovers, monkeypatch, args, message):
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT", "1s")
    code, err = failing_cli(["data", "generate", "--n", "4", "--size", "16", *args, "-o", str(tmp_path / "s.h5")])
    assert code == 1 and message in err, err
    assert leftovers(tmp_path) == []


def test_without_cluster_dask_is_not_imported(tmp_path):
    code = (
        "import sys; from perceptcore.cli import main; "
        f"assert main(['--quiet', 'data', 'generate', '--n', '2', '--size', '16', '-o', {str(tmp_path / 's.h5')!r}]) == 0; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_a_store_made_on_a_cluster_trains_exports_and_tracks_as_one_made_in_one_process(scheduler, tmp_path):
    argv = ["--quiet", "data", "generate", "--mode", "linear", "--trajectories", "12", "--frames", "8", "--size", "32"]
    stores = {"one": tmp_path / "one.h5", "cluster": tmp_path / "cluster.h5"}
    assert main([*argv, "-o", str(stores["one"])]) == 0
    assert main([*argv, "--cluster", scheduler, "--shards", "3", "-o", str(stores["cluster"])]) == 0
    made = {}
    for name, store in stores.items():
        run, model, track = (tmp_path / f"{name}_{part}" for part in ("run", "model.pcm", "track"))
        common = ["--data", str(store), "--device", "cpu", "--batch-size", "16"]
        assert main(["--quiet", "train", "inverse", "--epochs", "2", *common, "-o", str(run)]) == 0
        assert main(["--quiet", "export", "--inverse", str(run), "-o", str(model)]) == 0
        assert (
            main(
                [
                    "--quiet",
                    "track",
                    str(model),
                    str(store),
                    "--split",
                    "test",
                    "--method",
                    "inverse",
                    "--no-video",
                    "-o",
                    str(track),
                ]
            )
            == 0
        )
        made[name] = (torch.load(run / "weights.pt", weights_only=True), (track / "estimates.csv").read_text())
    (weights_one, estimates_one), (weights_cluster, estimates_cluster) = made.values()
    assert all(torch.equal(weights_one[k], weights_cluster[k]) for k in weights_one)
    assert estimates_one == estimates_cluster


def test_shards_open_as_the_merged_store(three, tmp_path):
    merged = shards.merge(three, tmp_path / "m.h5", progress=False)
    pattern = str(three[0].parent / "p*.h5")
    for split in (None, "reference", "train", "val", "test"):
        a, b = data.open(pattern, split=split), data.open(merged, split=split)
        assert isinstance(a, shards.ShardedStore) and len(a) == len(b)
        for name in ("indices", "states", "trajectory", "time"):
            assert torch.equal(getattr(a, name), getattr(b, name)), (split, name)
        rows = list(range(len(b)))[::-1]
        assert torch.equal(a.images(rows), b.images(rows))
        for item in (0, len(b) - 1):
            assert all(torch.equal(a[item][k], b[item][k]) for k in b[item])
    assert (
        data.open([str(p) for p in reversed(three)], split="train").indices.tolist()
        == data.open(merged, split="train").indices.tolist()
    )
    assert "shard" not in data.open(pattern).attrs


def test_training_reads_the_shards_as_one_store(three, tmp_path):
    pattern = str(three[0].parent / "p*.h5")
    merged = shards.merge(three, tmp_path / "m.h5", progress=False)
    weights = []
    for store, name in ((pattern, "shards"), (str(merged), "merged")):
        argv = ["--quiet", "train", "forward", "--model", "knnflow", "--k", "1", "--data", store, "--epochs", "1"]
        assert main([*argv, "--batch-size", "8", "--device", "cpu", "-o", str(tmp_path / name)]) == 0
        weights.append(torch.load(tmp_path / name / "weights.pt", weights_only=True))
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[1])


def test_a_pattern_that_matches_no_shard(tmp_path):
    with pytest.raises(FileNotFoundError, match="matches no store"):
        data.open(str(tmp_path / "none-*.h5"))


def test_data_info_reads_the_shards_as_the_merged_store(three, tmp_path, capsys):
    merged = shards.merge(three, tmp_path / "m.h5", progress=False)
    pattern = str(three[0].parent / "p*.h5")
    shown, whole = data.info(pattern), data.info(merged)
    assert shown.pop("path") == pattern and whole.pop("path") == str(merged)
    assert shown == whole
    assert main(["data", "info", pattern]) == 0
    assert f"{pattern}: 20 frames, 5 trajectories" in capsys.readouterr().out
