#!/usr/bin/env bash
# The main job: set up, then `perceptcore demo` (the paper's Fig. 1 loop from nothing: render a
# small arm4 dataset, train a 1-NN-FLOW and an inverse CNN briefly, estimate a state from a
# camera image, plan a path from it, predict the video along it). Writes ./demo/report.md.
# Extra arguments go to `perceptcore demo`.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$repo/scripts/setup.sh"
cd "$repo"
.venv/bin/perceptcore demo -o demo "$@"
