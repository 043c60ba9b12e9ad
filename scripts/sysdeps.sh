#!/usr/bin/env bash
# Install the Debian/Ubuntu system libraries that open3d and Qt need, when missing.
# Quick when nothing is missing (one dpkg-query). Without root or sudo it names
# exactly what to install and fails.
set -u
PKGS="python3-venv libusb-1.0-0 libgl1 libegl1 libvulkan1 mesa-vulkan-drivers libxkbcommon0 libxkbcommon-x11-0
libxcb1 libxcb-icccm4 libxcb-image0 libxcb-keysyms1 libxcb-randr0 libxcb-render-util0 libxcb-xinerama0
libxcb-xfixes0 libxcb-shape0 libxcb-cursor0 libxcb-xkb1 libdbus-1-3 libfontconfig1 libglib2.0-0 xvfb ${OAW_SYSDEPS_EXTRA:-}"
if ! command -v dpkg-query >/dev/null 2>&1; then
  echo "sysdeps: not a Debian/Ubuntu system; install the equivalents of: $(echo $PKGS)" >&2
  exit 0
fi
missing=""
for p in $PKGS; do
  # python3-venv is only needed when the interpreter cannot make a venv by itself
  if [ "$p" = python3-venv ] && python3 -c 'import ensurepip, venv' 2>/dev/null; then continue; fi
  status=$(dpkg-query -W -f='${Status}' "$p" 2>/dev/null || true)
  case "$status" in *"install ok installed"*) ;; *) missing="$missing $p" ;; esac
done
[ -z "$missing" ] && exit 0
echo "sysdeps: installing:$missing" >&2
if [ "$(id -u)" = 0 ]; then SUDO=""
elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then SUDO="sudo -n"
else
  echo "sysdeps: need root to install system libraries. Run:" >&2
  echo "  sudo apt-get update && sudo apt-get install -y$missing" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
if ! { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq --no-install-recommends $missing; } >/tmp/oaw-apt.log 2>&1; then
  cat /tmp/oaw-apt.log >&2
  echo "sysdeps: apt-get failed; install by hand:$missing" >&2
  exit 1
fi
