#!/usr/bin/env bash
# Sets up roomnav on a fresh Debian machine: system libraries, then a virtual environment in .venv.
#   ./setup.sh          runtime + simulator (enough for `roomnav demo`)
#   ./setup.sh --dev    also the test and lint tools, and PyTorch (the tests train small models)
#   ./setup.sh --train  also PyTorch (CPU) for training RoomNet
set -euo pipefail
cd "$(dirname "$0")"

extras="sim"
for arg in "$@"; do
  case "$arg" in
    --dev) extras="$extras,dev,train" ;;  # the tests train and export small RoomNets
    --train) extras="$extras,train" ;;
    *) echo "setup.sh: unknown option '$arg' (use --dev, --train)" >&2; exit 2 ;;
  esac
done

# System libraries: libusb for pyrealsense2, Mesa for MuJoCo's software rendering.
need_pkgs=()
ldconfig -p | grep -q 'libusb-1.0.so.0' || need_pkgs+=(libusb-1.0-0)
ldconfig -p | grep -q 'libEGL.so.1' || need_pkgs+=(libegl1 libgl1 libegl-mesa0)
ldconfig -p | grep -q 'libOSMesa.so' || need_pkgs+=(libosmesa6)
# --dev: systemd-analyze verifies the unit file in the tests (Debian's systemd package; not started here).
case ",$extras," in
  *,dev,*) command -v systemd-analyze > /dev/null || need_pkgs+=(systemd) ;;
esac
if [ ${#need_pkgs[@]} -gt 0 ]; then
  echo "setup.sh: installing system packages: ${need_pkgs[*]}"
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_pkgs[@]}"
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
# torch first, pinned, so that nothing later resolves a different (CUDA) build.
case ",$extras," in
  *,train,*) .venv/bin/python -m pip install -q "torch==2.13.0" ;;
esac
.venv/bin/python -m pip install -q -c constraints.txt -e ".[${extras}]"
echo "setup.sh: ready (.venv, extras: ${extras})"
