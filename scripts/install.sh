#!/usr/bin/env bash
# Creates .venv in the project root and installs ulfloc_ns with its test extra (and, as root on Debian or
# Ubuntu, the libusb that nerfstudio's ns-export needs). Idempotent.
# nerfstudio 1.1.5 pins gsplat 1.4.0, whose CUDA build fails with torch >= 2.7, so gsplat 1.5.3 goes in
# as a second step (pip then reports the pin as a conflict; splatfacto's calls work with 1.5.3).
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[test]"
.venv/bin/python -m pip install -q --no-deps gsplat==1.5.3
# ns-export imports open3d, which needs the system's libusb; Debian/Ubuntu's package is small. ns-render's
# videos need ffmpeg (not installed here: `apt-get install ffmpeg`).
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then
  if [ "$(id -u)" = 0 ] && command -v apt-get > /dev/null; then
    apt-get install -y -q libusb-1.0-0 > /dev/null || { apt-get update -q > /dev/null && apt-get install -y -q libusb-1.0-0 > /dev/null; }
  else
    echo "note: ns-export needs libusb-1.0 (sudo apt-get install libusb-1.0-0)"
  fi
fi
.venv/bin/python -c "import ulfloc_ns, gsplat; print('ulfloc_ns installed with gsplat', gsplat.__version__)"
