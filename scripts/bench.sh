#!/usr/bin/env bash
# The micro-benchmarks: set up, then run those of the C++ core and of the trackers, each
# against its anchor in one process, the kNN at scale with its goals, and how the cost of
# making data and of training grows, and data made in shards on a Dask cluster. Tables go to the
# terminal, JSON to bench/results/.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$repo/scripts/setup.sh"
cd "$repo/bench"
mkdir -p results
for name in warp knn kalman tracking; do
  echo
  echo "[main] bench_$name.py"
  ../.venv/bin/python "bench_$name.py" --json "results/$name.json" "$@"
done
echo
echo "[main] knn_scaling.py (random walks in 4 and 14 dimensions, up to 10^6 states: about 2 minutes)"
../.venv/bin/python knn_scaling.py --json results/knn_scaling.json
echo
echo "[main] cost_scaling.py (data generate and training against size, workers, batch and threads: about 3 minutes)"
../.venv/bin/python cost_scaling.py --json results/cost_scaling.json
echo
echo "[main] cluster_scaling.py (data generate through a local Dask cluster of 1 and 2 workers: about 3 minutes)"
../.venv/bin/python cluster_scaling.py --trajectories 192 --json results/cluster_scaling.json
echo
echo "[main] track_batch.py (8 videos tracked one after the other and on a local Dask cluster: about 1.5 minutes)"
../.venv/bin/python track_batch.py --json results/track_batch.json
echo
echo "[main] store_memory.py (training from a store in memory and from one 4x a 700 MiB cap, streamed: about 25 minutes)"
../.venv/bin/python store_memory.py --cap 700M --json results/store_memory.json
