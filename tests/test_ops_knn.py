"""NeighborIndex against a brute-force NumPy oracle, swept and fuzzed (hypothesis)."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import perceptcore
from perceptcore.ops import _knn_distinct

SEARCHES = ("tree", "trajectories")  # each search forced; "auto" picks one of them


def reference_knn(states, trajectory, queries, k, exclude=None):
    """Brute force: sort all points by distance, keep the first of each trajectory."""
    states = np.asarray(states, dtype=np.float64)
    queries = np.asarray(queries, dtype=np.float64)
    dist2 = ((queries[:, None, :] - states[None, :, :]) ** 2).sum(-1)
    out = np.full((len(queries), k), np.inf)
    for q in range(len(queries)):
        seen = set() if exclude is None else {int(exclude[q])}
        j = 0
        for i in np.argsort(dist2[q], kind="stable"):
            if j == k:
                break
            if int(trajectory[i]) not in seen:
                seen.add(int(trajectory[i]))
                out[q, j] = dist2[q, i]
                j += 1
    return out


def check_result(states, trajectory, queries, k, exclude, indices, dist2):
    """Indices valid, distinct trajectories, dist2 consistent, same distances as the oracle."""
    rtol = 1e-9 if dist2.dtype == torch.float64 else 1e-6  # float32 results are rounded
    indices, dist2 = indices.numpy(), dist2.numpy().astype(np.float64)
    expected = reference_knn(states, trajectory, queries, k, exclude)
    np.testing.assert_allclose(dist2, expected, rtol=rtol, atol=1e-12)
    filled = indices >= 0
    assert np.array_equal(filled, np.isfinite(expected))
    for q in range(len(queries)):
        picked = indices[q][filled[q]]
        assert len(set(trajectory[picked].tolist())) == len(picked)
        if exclude is not None:
            assert exclude[q] not in set(trajectory[picked].tolist())
        recomputed = ((np.asarray(states, np.float64)[picked] - np.asarray(queries, np.float64)[q]) ** 2).sum(-1)
        np.testing.assert_allclose(dist2[q][filled[q]], recomputed, rtol=1e-6, atol=1e-9)


def sample_inputs():
    """(states, trajectory, queries, k) over sizes, dimensions and trajectory layouts."""
    rng = np.random.default_rng(0)
    cases = []
    for n_points, dim, n_traj, k in [
        (1, 1, 1, 1),
        (50, 2, 50, 3),
        (300, 4, 20, 5),
        (2000, 3, 40, 10),
        (500, 6, 7, 10),
        (1000, 9, 100, 4),
        (64, 4, 64, 64),
    ]:
        states = rng.normal(size=(n_points, dim))
        trajectory = rng.integers(0, n_traj, n_points) * 7 - 3  # arbitrary, non-dense ids
        queries = rng.normal(size=(37, dim))
        cases.append((states, trajectory, queries, k))
    return cases


@pytest.mark.parametrize("search", SEARCHES)
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_matches_brute_force(dtype, search):
    rng = np.random.default_rng(1)
    for states, trajectory, queries, k in sample_inputs():
        states, queries = states.astype(dtype), queries.astype(dtype)
        index = perceptcore.NeighborIndex(states, trajectory, search=search)
        for exclude in (None, trajectory[rng.integers(0, len(trajectory), len(queries))]):
            indices, dist2 = index.query(queries, k, exclude=exclude)
            assert indices.dtype == torch.int64 and indices.shape == (len(queries), k)
            assert dist2.dtype == torch.from_numpy(queries).dtype
            check_result(states, trajectory, queries, k, exclude, indices, dist2)


def linear_trajectories(rng, count, frames, dim):
    start = rng.uniform(-3, 3, (count, 1, dim))
    end = rng.uniform(-3, 3, (count, 1, dim))
    t = np.linspace(0, 1, frames)[None, :, None]
    return (start + t * (end - start)).reshape(-1, dim), np.repeat(np.arange(count), frames)


@pytest.mark.parametrize("search", SEARCHES)
def test_dense_linear_trajectories_where_query_then_filter_fails(search):
    # 300 frames a trajectory: the 64 plain nearest neighbours of a frame lie on one or two
    # trajectories, so querying k0 = 64 and filtering cannot find 10 distinct ones.
    rng = np.random.default_rng(2)
    states, trajectory = linear_trajectories(rng, 30, 300, 4)
    index = perceptcore.NeighborIndex(states, trajectory, search=search)
    pick = rng.integers(0, len(states), 40)
    queries, exclude = states[pick] + rng.normal(0, 1e-3, (40, 4)), trajectory[pick]
    plain = np.argsort(((queries[:, None] - states[None]) ** 2).sum(-1), axis=1)[:, :64]
    assert max(len(set(trajectory[row])) for row in plain) < 10
    indices, dist2 = index.query(queries, 10, exclude=exclude)
    check_result(states, trajectory, queries, 10, exclude, indices, dist2)


@pytest.mark.parametrize("search", SEARCHES)
@pytest.mark.parametrize("offset", [0.0, 1e4])
def test_winding_trajectories_far_from_the_origin(offset, search):
    # Random walks: the index cuts them into pieces that stray from their lines, and the bounds
    # it prunes with must hold when the coordinates are large next to the steps.
    rng = np.random.default_rng(5)
    steps = rng.normal(0, 0.05, (60, 400, 5)).cumsum(axis=1) + rng.uniform(-2, 2, (60, 1, 5))
    states, trajectory = steps.reshape(-1, 5) + offset, np.repeat(np.arange(60), 400)
    index = perceptcore.NeighborIndex(states, trajectory, search=search)
    pick = rng.integers(0, len(states), 50)
    queries = np.concatenate([states[pick] + rng.normal(0, 0.02, (50, 5)), rng.uniform(-4, 4, (10, 5)) + offset])
    exclude = np.concatenate([trajectory[pick], rng.integers(0, 60, 10)])
    for k in (1, 5, 20):
        check_result(states, trajectory, queries, k, exclude, *index.query(queries, k, exclude=exclude))


@pytest.mark.parametrize("search", SEARCHES)
def test_fewer_trajectories_than_k_pads_with_minus_one_and_inf(search):
    states = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    index = perceptcore.NeighborIndex(states, np.array([5, 5, 9, 9]), search=search)
    indices, dist2 = index.query(np.array([[0.1, 0.0]]), 4)
    assert indices.tolist() == [[0, 2, -1, -1]]
    assert dist2[0, :2].tolist() == pytest.approx([0.01, 3.61]) and torch.isinf(dist2[0, 2:]).all()
    indices, _ = index.query(np.array([[0.1, 0.0]]), 4, exclude=np.array([5]))
    assert indices.tolist() == [[2, -1, -1, -1]]
    assert len(index) == 4 and index.dim == 2 and index.num_trajectories == 2


def test_index_keeps_its_own_copy():
    states = np.random.default_rng(3).normal(size=(100, 3))
    trajectory = np.arange(100)
    index = perceptcore.NeighborIndex(states, trajectory)
    expected = index.query(states[:5], 3)
    states[:] = 0
    trajectory[:] = 0
    for a, b in zip(index.query(np.random.default_rng(3).normal(size=(100, 3))[:5], 3), expected):
        assert torch.equal(a, b)


def test_pure_torch_path_matches_cpp():
    for states, trajectory, queries, k in sample_inputs():
        index = perceptcore.NeighborIndex(states, trajectory)
        exclude = torch.from_numpy(
            trajectory[: len(queries)] if len(trajectory) >= len(queries) else np.full(len(queries), 999)
        )
        q = torch.from_numpy(queries)
        cpp = index.query(q, k, exclude=exclude)
        pure = index._query_pure_torch(q, k, exclude)
        torch.testing.assert_close(cpp[1], pure[1])
        check_result(states, trajectory, queries, k, exclude.numpy(), *pure)


def test_opcheck():
    states, trajectory, queries, k = sample_inputs()[2]
    index = perceptcore.NeighborIndex(states, trajectory)
    q = torch.from_numpy(queries)
    torch.library.opcheck(_knn_distinct, (index._handle, q, k, None))
    torch.library.opcheck(_knn_distinct, (index._handle, q, k, torch.from_numpy(trajectory[: len(queries)])))


@settings(max_examples=60, deadline=None)
@given(
    data=st.data(),
    n_points=st.integers(1, 60),
    dim=st.integers(1, 5),
    n_traj=st.integers(1, 12),
    k=st.integers(1, 15),
    duplicates=st.booleans(),
    use_exclude=st.booleans(),
    search=st.sampled_from(SEARCHES),
)
def test_hypothesis(data, n_points, dim, n_traj, k, duplicates, use_exclude, search):
    # Small integer grids make exact ties and duplicate points common.
    coords = st.integers(-3, 3) if duplicates else st.floats(-10, 10, allow_nan=False, width=32)
    states = np.array(
        data.draw(st.lists(st.lists(coords, min_size=dim, max_size=dim), min_size=n_points, max_size=n_points)),
        dtype=np.float64,
    )
    trajectory = np.array(data.draw(st.lists(st.integers(0, n_traj - 1), min_size=n_points, max_size=n_points)))
    queries = np.array(
        data.draw(st.lists(st.lists(coords, min_size=dim, max_size=dim), min_size=1, max_size=8)), dtype=np.float64
    )
    exclude = (
        np.array(data.draw(st.lists(st.integers(0, n_traj), min_size=len(queries), max_size=len(queries))))
        if use_exclude
        else None
    )
    index = perceptcore.NeighborIndex(states, trajectory, search=search)
    check_result(states, trajectory, queries, k, exclude, *index.query(queries, k, exclude=exclude))


@pytest.mark.parametrize("search", SEARCHES)
def test_single_point_trajectories(search):
    states = np.random.default_rng(4).normal(size=(200, 4))
    index = perceptcore.NeighborIndex(states, np.arange(200), search=search)
    indices, dist2 = index.query(states[:10], 5)
    assert indices[:, 0].tolist() == list(range(10)) and torch.all(dist2[:, 0] == 0)
    check_result(states, np.arange(200), states[:10], 5, None, indices, dist2)


def random_walks(rng, count, frames, dim, step):
    steps = rng.normal(0, step, (count, frames, dim)).cumsum(axis=1) + rng.uniform(-np.pi, np.pi, (count, 1, dim))
    return steps.reshape(-1, dim), np.repeat(np.arange(count), frames)


def test_auto_picks_the_search_by_trajectories_where_they_lie_apart_and_the_tree_where_they_cross():
    rng = np.random.default_rng(6)
    # 14 joints: each walk's 100 states lie within about 1.2 of its mean, the walks about 9 apart.
    apart = perceptcore.NeighborIndex(*random_walks(rng, 400, 100, 14, 0.05))
    # One joint: forty back-and-forth sweeps over the same range, every one crossing every other.
    sweeps = np.tile(np.sin(np.linspace(0, 6 * np.pi, 500)), 40)[:, None] + rng.normal(0, 1e-3, (20000, 1))
    crossing = perceptcore.NeighborIndex(sweeps, np.repeat(np.arange(40), 500))
    assert (apart.search, crossing.search) == ("trajectories", "tree")
    assert (
        perceptcore.NeighborIndex(sweeps, np.repeat(np.arange(40), 500), search="trajectories").search == "trajectories"
    )


@pytest.mark.parametrize("search", SEARCHES)
def test_random_walks_in_many_dimensions_match_brute_force(search):
    rng = np.random.default_rng(7)
    states, trajectory = random_walks(rng, 150, 100, 14, 0.05)
    index = perceptcore.NeighborIndex(states, trajectory, search=search)
    pick = rng.integers(0, len(states), 40)
    for k in (2, 10):
        queries, exclude = states[pick], trajectory[pick]
        check_result(states, trajectory, queries, k, exclude, *index.query(queries, k, exclude=exclude))


@pytest.mark.parametrize(
    ("states", "trajectory", "error", "match"),
    [
        (
            np.zeros((0, 3)),
            np.zeros(0, dtype=np.int64),
            ValueError,
            r"states must have shape \[N, n\] with N, n >= 1, got shape \[0, 3\]",
        ),
        (np.zeros(5), np.zeros(5, dtype=np.int64), ValueError, r"states must have shape \[N, n\]"),
        (
            np.zeros((5, 2)),
            np.zeros(4, dtype=np.int64),
            ValueError,
            r"trajectory must have shape \[5\] to match states, got shape \[4\]",
        ),
        (np.zeros((5, 2)), np.zeros(5), TypeError, r"trajectory must hold integers"),
        (
            np.zeros((5, 2), dtype=np.int64),
            np.zeros(5, dtype=np.int64),
            TypeError,
            r"states must hold floating-point numbers",
        ),
        (
            np.array([[0.0, np.nan]] * 3),
            np.zeros(3, dtype=np.int64),
            ValueError,
            r"states contains NaN or infinite values",
        ),
        (
            np.array([[0.0, np.inf]] * 3),
            np.zeros(3, dtype=np.int64),
            ValueError,
            r"states contains NaN or infinite values",
        ),
        ("states", np.zeros(3, dtype=np.int64), TypeError, r"states must be a tensor or array"),
    ],
)
def test_bad_index_input(states, trajectory, error, match):
    with pytest.raises(error, match=match):
        perceptcore.NeighborIndex(states, trajectory)


@pytest.mark.parametrize(
    ("queries", "k", "exclude", "error", "match"),
    [
        (np.zeros((4, 3)), 2, None, ValueError, r"queries must have shape \[M, 2\], got shape \[4, 3\]"),
        (np.zeros(2), 2, None, ValueError, r"queries must have shape \[M, 2\]"),
        (np.zeros((4, 2)), 0, None, ValueError, r"k must be >= 1, got 0"),
        (np.zeros((4, 2)), 2.5, None, TypeError, r"k must be an int"),
        (
            np.zeros((4, 2)),
            2,
            np.zeros(3, dtype=np.int64),
            ValueError,
            r"exclude must have shape \[4\] to match queries, got shape \[3\]",
        ),
        (np.zeros((4, 2)), 2, np.zeros(4), TypeError, r"exclude must hold integers"),
        (np.full((4, 2), np.nan), 2, None, ValueError, r"queries contains NaN or infinite values"),
    ],
)
def test_bad_query_input(queries, k, exclude, error, match):
    index = perceptcore.NeighborIndex(np.random.default_rng(0).normal(size=(10, 2)), np.arange(10))
    with pytest.raises(error, match=match):
        index.query(queries, k, exclude=exclude)


def test_an_unknown_search_is_refused():
    with pytest.raises(ValueError, match="search must be one of 'auto', 'tree', 'trajectories', got 'fast'"):
        perceptcore.NeighborIndex(np.zeros((3, 2)), np.arange(3), search="fast")
