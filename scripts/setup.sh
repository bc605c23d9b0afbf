#!/usr/bin/env bash
# Set up everything twincell needs on a fresh Debian 12 machine: system packages (lavapipe Vulkan from
# bookworm-backports for CPU rendering, qemu-user 10 from there for the cross-CPU tests, libusb for
# open3d), a virtual environment in .venv, and the
# project installed into it in editable mode. Safe to run again; it skips what is already there.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=0
if ! dpkg -s libusb-1.0-0 >/dev/null 2>&1; then need_apt=1; fi
if ! command -v qemu-x86_64 >/dev/null 2>&1; then need_apt=1; fi  # the cross-CPU tests emulate other CPUs
lvp_version=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)
case "$lvp_version" in 2[4-9].*|[3-9][0-9].*) ;; *) need_apt=1 ;; esac
if [ "$need_apt" = 1 ]; then
  if [ "$(id -u)" != 0 ]; then echo "setup: system packages are missing and this is not root; run as root" >&2; exit 1; fi
  if [ ! -f /etc/apt/sources.list.d/twincell-backports.sources ]; then
    cat > /etc/apt/sources.list.d/twincell-backports.sources <<'SRC'
Types: deb
URIs: http://deb.debian.org/debian
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRC
  fi
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 qemu-user >/dev/null
  apt-get install -y -qq libusb-1.0-0 libgomp1 >/dev/null
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip >/dev/null
fi
# torch first and pinned: an unpinned torch pulls a CUDA build of several GB.
.venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".[dev]"
echo "setup: done ($(.venv/bin/python --version), $(.venv/bin/python -c 'import sapien; print("sapien", sapien.__version__)'))"
