"""The trajectory-exclusive kNN in many dimensions and at scale: perceptcore.NeighborIndex
against SciPy's plain cKDTree query of the same points and against brute force in torch.

Random-walk trajectories (``--length`` states each, steps N(0, ``--step``^2) per joint from a
uniform start in [-pi, pi]^n) and, with ``--lerobot``, the joint states of a LeRobot dataset's
episodes (episodes as trajectories). The queries are ``--queries`` of the index's own states,
each excluding its own trajectory; one neighbour per trajectory. Anchors, timed in one run on
the same queries and threads: cKDTree's plain k-nearest query (no constraint: its answer lies on
the query's own trajectory, a step away), and brute force (torch: every distance, the minimum per
trajectory, the k smallest), timed on up to ``--brute-queries`` of the queries and scaled to all
of them. Every case checks the index's distances against the brute-force answers of those
queries. The ball column is the median count of states within each query's answer (the distance
of its k-th trajectory), what any search that visits every state inside the answer must read;
the plain query's holds k. Goals: <= 1.3x the plain query in 4-D, <= 5x at N = 50,000 and
<= 10x at 1,000,000 in 14-D, >= 10x faster than brute force in 14-D, at or below the plain query
on the dataset's states. The sweeps time k = 5 against N (4-D) and against the dimension
(N = 100,000).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

import perceptcore
from perceptcore.data.lerobot import LeRobotDataset
from perceptcore.training.loop import cpu_name

GOALS = {4: 1.3, 14: {50_000: 5.0, 1_000_000: 10.0}}  # the plain query's time times this, at most


def random_walks(rng: np.random.Generator, n: int, dim: int, length: int, step: float) -> tuple[np.ndarray, np.ndarray]:
    count = n // length
    start = rng.uniform(-np.pi, np.pi, (count, 1, dim))
    walks = start + np.cumsum(rng.normal(0, step, (count, length, dim)), axis=1)
    return walks.reshape(-1, dim), np.repeat(np.arange(count), length)


def lerobot_states(root: Path, columns: slice) -> tuple[np.ndarray, np.ndarray]:
    dataset = LeRobotDataset(root)
    camera = dataset.cameras[0]
    states, trajectory = [], []
    for index in dataset.episode_indices:
        episode = dataset.episode(index, camera, "observation.state")
        states.append(episode.states[:, columns])
        trajectory.append(np.full(len(episode.states), index))
    return np.concatenate(states), np.concatenate(trajectory)


def brute_force(states: torch.Tensor, dense: torch.Tensor, queries: torch.Tensor, exclude: torch.Tensor, k: int):
    """The squared distances [M, k] of each query's k nearest trajectories, by every distance."""
    out = []
    trajectories = int(dense.max()) + 1
    for start in range(0, len(queries), 64):
        d = torch.cdist(queries[start : start + 64], states).square()
        d.masked_fill_(dense[None] == exclude[start : start + 64, None], float("inf"))
        best = torch.full((len(d), trajectories), float("inf"), dtype=d.dtype)
        best = best.scatter_reduce(1, dense.expand(len(d), -1), d, "amin")
        out.append(best.topk(k, dim=1, largest=False).values)
    return torch.cat(out)


def best_of(repeats: int, fn, *args, **kwargs) -> float:
    """The fastest of ``repeats`` timed calls fn(*args, **kwargs), after an untimed one."""
    fn(*args, **kwargs)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn(*args, **kwargs)
        times.append(time.perf_counter() - start)
    return min(times)


def measure(name: str, states: np.ndarray, trajectory: np.ndarray, ks, args, rng, brute: bool = True) -> list[dict]:
    """Rows of one data set: ours, the plain query and (with ``brute``) brute force, per k."""
    pick = rng.choice(len(states), min(args.queries, len(states)), replace=False)
    queries, exclude = states[pick], trajectory[pick]
    started = time.perf_counter()
    index = perceptcore.NeighborIndex(states, trajectory)
    build = time.perf_counter() - started
    tree = cKDTree(states)
    threads = torch.get_num_threads()
    ids, dense = np.unique(trajectory, return_inverse=True)
    tensors = torch.from_numpy(states), torch.from_numpy(dense)
    some = slice(0, min(args.brute_queries, len(pick)))
    rows = []
    for k in ks:
        ours = best_of(args.repeats, index.query, queries, k, exclude=exclude)
        plain = best_of(args.repeats, tree.query, queries, k=k, workers=threads)
        _, dist2 = index.query(queries, k, exclude=exclude)
        q = torch.from_numpy(queries[some])
        ex = torch.from_numpy(np.searchsorted(ids, exclude[some]))
        oracle = brute_force(*tensors, q, ex, k)
        agree = bool(torch.allclose(dist2[some].double(), oracle, rtol=1e-9, atol=1e-9))
        row = {"case": name, "n": len(states), "dim": states.shape[1], "k": k, "ours_ms": ours * 1e3}
        row |= {"plain_ms": plain * 1e3, "search": index.search, "build_s": build, "agree": agree}
        if brute:
            seconds = best_of(1, brute_force, *tensors, q, ex, k)
            row["brute_ms"] = seconds * len(pick) / len(q) * 1e3
        radius = np.sqrt(dist2[:, -1].numpy())
        inside = tree.query_ball_point(queries[some], radius[some], workers=threads, return_length=True)
        row["ball"] = float(np.median(inside))
        rows.append(row)
        print(f"  {name} k={k}: {row['ours_ms']:.1f} ms, plain {row['plain_ms']:.1f} ms", flush=True)
    return rows


def goal(row: dict) -> float | None:
    wanted = GOALS.get(row["dim"]) if row["case"].startswith("random") else 1.0
    return wanted.get(row["n"]) if isinstance(wanted, dict) else wanted


def print_tables(rows: list[dict], n_sweep: list[dict], dim_sweep: list[dict], args) -> None:
    print(f"\n## Trajectory-exclusive kNN ({args.queries} queries, {torch.get_num_threads()} threads, {cpu_name()})\n")
    print(
        "| states | N | dim | k | search | ours (ms) | plain cKDTree (ms) | ours / plain | goal | brute force (ms) | "
        "brute / ours | ball | agrees with brute force |"
    )
    print("|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---|")
    for r in rows:
        wanted = goal(r)
        brute = f"{r['brute_ms']:.0f} | {r['brute_ms'] / r['ours_ms']:.1f}x" if "brute_ms" in r else "| "
        print(
            f"| {r['case']} | {r['n']} | {r['dim']} | {r['k']} | {r['search']} | {r['ours_ms']:.1f} | "
            f"{r['plain_ms']:.1f} | {r['ours_ms'] / r['plain_ms']:.2f}x | {f'{wanted:g}x' if wanted else ''} | "
            f"{brute} | {r['ball']:.0f} | {'yes' if r['agree'] else 'NO'} |"
        )
    for title, sweep, key in (("N, 4-D", n_sweep, "n"), ("dimension, N = 100,000", dim_sweep, "dim")):
        if sweep:
            print(f"\n### k = 5 against {title}\n")
            print(f"| {key} | search | ours (ms) | plain (ms) | ours / plain | ours per query (us) | build (s) |")
            print("|---:|---|---:|---:|---:|---:|---:|")
            for r in sweep:
                print(
                    f"| {r[key]} | {r['search']} | {r['ours_ms']:.1f} | {r['plain_ms']:.1f} | "
                    f"{r['ours_ms'] / r['plain_ms']:.2f}x | {r['ours_ms'] * 1e3 / args.queries:.1f} | {r['build_s']:.2f} |"
                )


def ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="50000,1000000", help="N of the random walks (default 50000,1000000)")
    p.add_argument("--dims", default="4,14", help="their dimensions (default 4,14)")
    p.add_argument("--ks", default="2,5,10")
    p.add_argument("--length", type=int, default=100, help="states per random walk (default 100)")
    p.add_argument("--step", type=float, default=0.05, help="std of a walk's step per joint, radians (default 0.05)")
    p.add_argument("--lerobot", type=Path, default=None, help="a LeRobot dataset whose episodes' states to add")
    p.add_argument("--columns", default="0:14", help="its state columns (default 0:14)")
    p.add_argument("--queries", type=int, default=2000)
    p.add_argument("--brute-queries", type=int, default=200, help="queries brute force is timed on and checks")
    p.add_argument("--sweep-sizes", default="10000,100000,1000000", help="N of the 4-D sweep ('' for none)")
    p.add_argument("--sweep-dims", default="2,4,8,14,26", help="dimensions of the sweep at N = 100,000")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats, the fastest reported (default 3)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    ks = ints(args.ks)
    rows = []
    for dim in ints(args.dims):
        for n in ints(args.sizes):
            states, trajectory = random_walks(rng, n, dim, args.length, args.step)
            rows += measure("random walks", states, trajectory, ks, args, rng)
    if args.lerobot is not None:
        start, stop = (int(v) for v in args.columns.split(":"))
        rows += measure(args.lerobot.name, *lerobot_states(args.lerobot, slice(start, stop)), ks, args, rng)
    n_sweep = [
        measure("random walks", *random_walks(rng, n, 4, args.length, args.step), [5], args, rng, brute=False)[0]
        for n in ints(args.sweep_sizes)
    ]
    dim_sweep = [
        measure("random walks", *random_walks(rng, 100_000, dim, args.length, args.step), [5], args, rng, brute=False)[
            0
        ]
        for dim in ints(args.sweep_dims)
    ]
    print_tables(rows, n_sweep, dim_sweep, args)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        record = {"queries": args.queries, "threads": torch.get_num_threads(), "cpu": cpu_name()}
        args.json.write_text(json.dumps(record | {"rows": rows, "n_sweep": n_sweep, "dim_sweep": dim_sweep}, indent=2))


if __name__ == "__main__":
    main()
