#!/usr/bin/env bash
# Install vtwam into ./.venv on a fresh Debian/Ubuntu machine with Python 3.11.
#   bash scripts/install.sh          # runtime
#   bash scripts/install.sh --dev    # plus pytest and ruff
# Headless rendering uses EGL (Mesa's software renderer when there is no GPU): if libEGL is missing, the
# Debian packages libegl1, libgl1 and libegl-mesa0 are installed first (as root, or with sudo).
set -euo pipefail
cd "$(dirname "$0")/.."

extras=""
[ "${1:-}" = "--dev" ] && extras="[dev]"

if ! ldconfig -p 2>/dev/null | grep -q "libEGL.so.1"; then
  if command -v apt-get >/dev/null 2>&1; then
    sudo_cmd=""
    [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
    $sudo_cmd apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq libegl1 libgl1 libegl-mesa0
  else
    echo "libEGL not found and apt-get unavailable: install your system's EGL/Mesa packages" >&2
  fi
fi

python3 -m venv .venv
.venv/bin/pip install -q --upgrade pip
# The CPU build of PyTorch first, pinned: a plain `torch` requirement could pull a multi-GB CUDA build.
.venv/bin/pip install -q "torch==2.13.0"
.venv/bin/pip install -q -e ".${extras}"
echo "vtwam installed in .venv"
