#!/usr/bin/env bash
# One command installs everything SAI Console needs on a fresh Debian machine:
# system libraries (EGL/Mesa for offscreen MuJoCo rendering, Chromium for browser tests, openssl
# for the secured-bus tests' certificates, iproute2 for the network-namespace test) and a
# virtual environment .venv with the project and its development tools.
set -euo pipefail
cd "$(dirname "$0")"

need_apt=()
[ -e /usr/lib/x86_64-linux-gnu/libEGL.so.1 ] || [ -e /usr/lib/aarch64-linux-gnu/libEGL.so.1 ] || need_apt+=(libegl1 libegl-mesa0 libgl1-mesa-dri)
command -v chromium >/dev/null 2>&1 || need_apt+=(chromium)
command -v openssl >/dev/null 2>&1 || need_apt+=(openssl)
command -v ip >/dev/null 2>&1 || need_apt+=(iproute2)
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" -eq 0 ]; then SUDO=""; else SUDO="sudo"; fi
  echo "installing system packages: ${need_apt[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_apt[@]}"
fi

PYTHON="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# torch==2.13.0 is pinned in pyproject.toml: the CPU build (an unpinned torch pulls CUDA).
.venv/bin/python -m pip install -q -e ".[dev]"
echo "installed: $(.venv/bin/sai-console --help >/dev/null && echo sai-console OK)"
