"""Trajectory-distinct kNN: perceptcore.NeighborIndex against scipy's cKDTree.

Data as in the paper's real-robot protocol: frames along random linear joint trajectories, a random
subset of them the reference set, other frames the queries, k distinct trajectories per query and
the query's own trajectory excluded. Anchors, in one run and on the same threads:
  * cKDTree with grown-k filtering: query k0 = 64 neighbours, keep the nearest per trajectory
    (skipping the excluded one), and double k0 for the queries still short of k;
  * cKDTree's plain, unconstrained k-nearest query: the speed of light for a KD-tree;
  * cKDTree's ball query at each query's answer radius (the distance of its k-th distinct
    trajectory, known here in advance): what any search that visits every reference point
    inside the answer must at least pay. The constrained answer's ball holds far more points
    than the plain query's k (the median count is printed), which is why a distinct-trajectory
    search cannot match the plain query.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

import perceptcore
from _harness import parser, report, row, setup


def linear_trajectories(
    rng: np.random.Generator, trajectories: int, frames: int, dim: int
) -> tuple[np.ndarray, np.ndarray]:
    """Joint states along straight lines between random start and end poses in [-pi, pi]."""
    start = rng.uniform(-np.pi, np.pi, (trajectories, 1, dim))
    end = rng.uniform(-np.pi, np.pi, (trajectories, 1, dim))
    t = np.linspace(0.0, 1.0, frames)[None, :, None]
    states = (start + t * (end - start)).reshape(-1, dim)
    return states, np.repeat(np.arange(trajectories), frames)


def grown_k_filter(
    tree: cKDTree, trajectory: np.ndarray, queries: np.ndarray, k: int, exclude: np.ndarray, workers: int
) -> np.ndarray:
    """The usual workaround: over-query, filter to distinct trajectories, grow k where short."""
    result = np.full((len(queries), k), -1, dtype=np.int64)
    todo = np.arange(len(queries))
    k0 = 64
    while len(todo):
        k0 = min(k0, len(trajectory))
        _, idx = tree.query(queries[todo], k=k0, workers=workers)
        short = []
        for row_i, q in enumerate(todo):
            seen, picked = {exclude[q]}, []
            for i in idx[row_i]:
                t = trajectory[i]
                if t not in seen:
                    seen.add(t)
                    picked.append(i)
                    if len(picked) == k:
                        break
            if len(picked) == k or k0 == len(trajectory):
                result[q, : len(picked)] = picked
            else:
                short.append(q)
        todo = np.asarray(short, dtype=np.int64)
        k0 *= 2
    return result


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--trajectories", type=int, default=500)
    p.add_argument("--frames", type=int, default=450, help="frames recorded per trajectory")
    p.add_argument("--references", type=int, default=50_000, help="frames drawn at random as the reference set")
    p.add_argument("--dim", type=int, default=4)
    p.add_argument("--queries", type=int, default=2000)
    p.add_argument("--k", type=int, default=10)
    args = p.parse_args()
    threads = setup(args)
    rng = np.random.default_rng(0)
    frames, frame_trajectory = linear_trajectories(rng, args.trajectories, args.frames, args.dim)
    # As in the paper: a random subset of all frames is the reference set; the queries are other
    # frames (training samples), each excluding its own trajectory.
    order = rng.permutation(len(frames))
    states, trajectory = frames[order[: args.references]], frame_trajectory[order[: args.references]]
    pick = order[args.references : args.references + args.queries]
    queries, exclude = frames[pick], frame_trajectory[pick]

    index = perceptcore.NeighborIndex(states, trajectory)
    tree = cKDTree(states)
    ours_idx, _ = index.query(queries, args.k, exclude=exclude)
    theirs_idx = grown_k_filter(tree, trajectory, queries, args.k, exclude, threads)
    d_ours = ((states[ours_idx.numpy()] - queries[:, None]) ** 2).sum(-1)
    d_theirs = ((states[theirs_idx] - queries[:, None]) ** 2).sum(-1)
    agree = bool(np.allclose(d_ours, d_theirs))
    radius = np.sqrt(d_ours[:, -1])
    inside = np.array([len(hits) for hits in tree.query_ball_point(queries, radius, workers=threads)])

    r = args.repeats
    n = len(states)
    rows = [
        row(
            f"distinct k={args.k} + exclusion, N={n}, M={args.queries}",
            lambda: index.query(queries, args.k, exclude=exclude),
            "cKDTree grown-k filter",
            lambda: grown_k_filter(tree, trajectory, queries, args.k, exclude, threads),
            r,
        ),
        row(
            f"distinct k={args.k} + exclusion, N={n}, M={args.queries}",
            lambda: index.query(queries, args.k, exclude=exclude),
            f"cKDTree plain k={args.k} (no constraint)",
            lambda: tree.query(queries, k=args.k, workers=threads),
            r,
        ),
        row(
            f"distinct k={args.k} + exclusion, N={n}, M={args.queries}",
            lambda: index.query(queries, args.k, exclude=exclude),
            "cKDTree ball query at the answer's radius",
            lambda: tree.query_ball_point(queries, radius, workers=threads),
            r,
        ),
    ]
    for entry in rows:
        entry["us_per_query"] = entry["seconds"] / args.queries * 1e6
        entry["anchor_us_per_query"] = entry["anchor_seconds"] / args.queries * 1e6
    title = f"kNN ({n} references from {args.trajectories} linear trajectories x {args.frames} frames, {args.dim}-D, {threads} threads)"
    report(
        title,
        rows,
        args,
        {"results_agree_with_grown_k": agree, "median_points_inside_answer": float(np.median(inside))},
    )
    print(
        f"\nper query: ours {rows[0]['us_per_query']:.2f} us, grown-k {rows[0]['anchor_us_per_query']:.2f} us, "
        f"plain cKDTree {rows[1]['anchor_us_per_query']:.2f} us; distances agree with grown-k: {agree}"
    )
    print(
        f"reference points within the answer's radius: median {np.median(inside):.0f} "
        f"(the plain query's ball holds {args.k})"
    )


if __name__ == "__main__":
    main()
