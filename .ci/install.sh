#!/usr/bin/env bash
# Installs everything stars-gs-ns needs on a fresh Debian machine (root) into ./.venv:
# system packages, the torch pair that works on these machines, and the project with test extras.
set -euo pipefail
cd "$(dirname "$0")/.."
export DEBIAN_FRONTEND=noninteractive PIP_DISABLE_PIP_VERSION_CHECK=1
if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
  # libusb: open3d 0.20 links it; libgl1/libgomp1: open3d and opencv runtime libraries
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends libusb-1.0-0 libgl1 libgomp1 >/dev/null
fi
# The torch pair unpacks to about 5.5 GB; a full disk otherwise fails halfway through pip.
need_kb=$((8 * 1024 * 1024))
if [ ! -d .venv/lib/python3.11/site-packages/torch ]; then
  avail_kb=$(df -Pk . | awk 'NR == 2 {print $4}')
  if [ "$avail_kb" -lt "$need_kb" ]; then
    echo "error: $((avail_kb / 1024)) MiB free under $(pwd); the install needs about 8 GiB (free some disk, e.g. old clones in /tmp)" >&2
    exit 1
  fi
fi
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip setuptools wheel
# torch/torchvision must be installed as this pair (other pairs break torchvision here).
.venv/bin/python -m pip install -q --no-cache-dir torch==2.14.1 torchvision==0.29.1
.venv/bin/python -m pip install -q --no-cache-dir -e ".[dev]"
echo "stars-gs-ns installed in $(pwd)/.venv"
