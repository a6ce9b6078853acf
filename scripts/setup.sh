#!/usr/bin/env bash
# Set up fringescan on a fresh Debian/Ubuntu machine: system libraries (as root, with apt),
# a virtual environment in .venv, and the project with its test, GUI and hardware-driver extras.
# Safe to run again: it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

# open3d needs libusb and libgomp; VTK and Qt need libGL/EGL, fontconfig and the xcb libraries;
# the GUI tests need Xvfb. The device drivers' tests: Aravis's fake GigE Vision camera
# (aravis-tools) and its typelib, the headers PyGObject builds against, iproute2 for the
# tests' private network namespace, xwd (x11-apps) to read a screen projector's pixels back.
APT_PACKAGES="libusb-1.0-0 libgomp1 libgl1 libegl1 libgl1-mesa-dri libegl-mesa0 libglib2.0-0 libfontconfig1 libdbus-1-3 \
libxkbcommon0 libxkbcommon-x11-0 libxcb-cursor0 libxcb-icccm4 libxcb-image0 libxcb-keysyms1 \
libxcb-randr0 libxcb-render-util0 libxcb-shape0 libxcb-xinerama0 libxcb-xkb1 xvfb xauth \
aravis-tools gir1.2-aravis-0.8 libgirepository1.0-dev libcairo2-dev pkg-config iproute2 x11-apps"
missing=""
for p in $APT_PACKAGES; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
if [ -n "$missing" ]; then
  if [ "$(id -u)" -ne 0 ] && ! command -v sudo >/dev/null; then
    echo "setup: these system packages are missing and I am not root:$missing" >&2
    exit 1
  fi
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  echo "setup: installing system packages:$missing"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends $missing >/dev/null
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  "$PY" -m venv .venv
fi
stamp=.venv/.fringescan-installed
if [ ! -f "$stamp" ] || [ setup.cfg -nt "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "setup: installing fringescan and its dependencies into .venv (first time: a few minutes)"
  .venv/bin/python -m pip install -q --upgrade pip setuptools wheel
  .venv/bin/python -m pip install -q -e ".[test,gui,bench,hardware,batch]"
  touch "$stamp"
fi
.venv/bin/python -c "import fringescan.processing, open3d, cv2; print('setup: ok, open3d', open3d.__version__, 'opencv', cv2.__version__)"
# the kernels compiled into numba's on-disk cache now, not inside the first scan (where the
# compile holds the GIL and freezes the window); under a second once cached
.venv/bin/python -m fringescan.processing.warm
