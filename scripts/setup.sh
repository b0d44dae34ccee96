#!/usr/bin/env bash
# Prepares a checkout on a fresh Debian machine, doing only what is missing: the Debian packages
# the C++ core builds against, a virtual environment in .venv, torch (CPU build 2.13.0 unless a
# torch >= 2.13 is already there, e.g. a CUDA build you installed), and perceptcore itself; with
# --tests also Chromium and its WebDriver, which the tests of web pages and videos drive.
# Run by scripts/main.sh and scripts/test.sh; safe to run again.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"

say() { echo "[setup] $*"; }

packages=(g++ libeigen3-dev libnanoflann-dev)
[ "${1:-}" = "--tests" ] && packages+=(chromium chromium-driver)
missing=()
for pkg in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if ((${#missing[@]})); then
  say "installing Debian packages: ${missing[*]}"
  sudo_cmd=()
  [ "$(id -u)" -eq 0 ] || sudo_cmd=(sudo)
  "${sudo_cmd[@]}" apt-get update -qq
  DEBIAN_FRONTEND=noninteractive "${sudo_cmd[@]}" apt-get install -y -qq "${missing[@]}" >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
  say "creating .venv"
  python3 -m venv .venv
fi
py=.venv/bin/python

if ! "$py" -c 'import sys, torch; v = tuple(int(p) for p in torch.__version__.split("+")[0].split(".")[:2]); sys.exit(v < (2, 13))' 2>/dev/null; then
  say "installing torch 2.13.0 (CPU build)"
  "$py" -m pip install -q --disable-pip-version-check torch==2.13.0
fi

say "building and installing perceptcore (C++ core: incremental rebuild in build/)"
"$py" -m pip install -q --disable-pip-version-check ".[test,bench]"
