#!/usr/bin/env bash
# The micro-benchmarks: set up, then run those of the C++ core and of the trackers, each
# against its anchor in one process. Tables go to the terminal, JSON to bench/results/.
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
