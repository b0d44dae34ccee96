#!/usr/bin/env bash
# The main job (for now): set up, then run the three micro-benchmarks of the C++ core, each
# against its anchor in one process. Tables go to the terminal, JSON to bench/results/.
# The warp benchmark runs a second time with OMP_WAIT_POLICY=PASSIVE: torch's OpenMP workers
# otherwise spin after each torch op and take cores from perceptcore's own threads.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$repo/scripts/setup.sh"
cd "$repo/bench"
mkdir -p results
py=../.venv/bin/python
for name in warp knn kalman; do
  echo
  echo "[main] bench_$name.py"
  "$py" "bench_$name.py" --json "results/$name.json" "$@"
done
echo
echo "[main] bench_warp.py with OMP_WAIT_POLICY=PASSIVE"
OMP_WAIT_POLICY=PASSIVE "$py" bench_warp.py --json results/warp_passive_omp.json "$@"
