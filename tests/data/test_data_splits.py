import numpy as np
import pytest

from perceptcore.data.splits import DEFAULT_SPLITS, assign_splits, parse_splits


def test_parse_fractions_and_counts():
    assert parse_splits("reference=0.5,train=3, test=0.25") == {"reference": 0.5, "train": 3, "test": 0.25}
    assert set(parse_splits(DEFAULT_SPLITS)) == {"reference", "train", "val", "test"}


@pytest.mark.parametrize(
    "spec, words",
    [
        ("", "names no split"),
        ("bogus=0.5", "bogus=0.5"),
        ("train", "name=size"),
        ("train=abc", "not a number"),
        ("train=1.5", "fraction"),
        ("train=-2", "count >= 0"),
        ("train=0.6,test=0.6", "add up to 1.2"),
        ("train=0.5,train=0.2", "twice"),
    ],
)
def test_parse_rejects(spec, words):
    with pytest.raises(ValueError, match="^splits") as err:
        parse_splits(spec)
    assert words in str(err.value)


@pytest.mark.parametrize("trajectories", [1, 3, 10, 97])
def test_splits_are_trajectory_disjoint_and_cover(trajectories):
    rng = np.random.default_rng(trajectories)
    trajectory = np.repeat(rng.permutation(1000)[:trajectories], rng.integers(1, 5, trajectories))
    splits = assign_splits(trajectory, parse_splits(DEFAULT_SPLITS), seed=0)
    owners = [set(trajectory[idx]) for idx in splits.values()]
    for i in range(len(owners)):
        for j in range(i + 1, len(owners)):
            assert not owners[i] & owners[j]
    assert sorted(np.concatenate(list(splits.values()))) == list(range(len(trajectory)))
    if trajectories >= 4:
        assert all(len(idx) for idx in splits.values()), "every split with a non-zero fraction gets a trajectory"


def test_split_sizes_follow_the_spec():
    trajectory = np.arange(100)
    splits = assign_splits(trajectory, parse_splits("reference=10,train=0.5,test=0.25"), seed=1)
    assert {k: len(v) for k, v in splits.items()} == {"reference": 10, "train": 45, "test": 23}
    again = assign_splits(trajectory, parse_splits("reference=10,train=0.5,test=0.25"), seed=1)
    assert all(np.array_equal(splits[k], again[k]) for k in splits)


def test_counts_beyond_the_data_are_rejected():
    with pytest.raises(ValueError, match="asks for 12 trajectories but the data has 5"):
        assign_splits(np.arange(5), {"train": 12}, seed=0)
