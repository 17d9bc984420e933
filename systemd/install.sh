#!/usr/bin/env bash
# Installs roomnav as the robot's systemd service.
#   sudo systemd/install.sh              /opt/roomnav/venv, user roomnav, /etc/roomnav/roomnav.toml,
#                                        the unit, the can0 link, the udev rules; the unit enabled
#   systemd/install.sh --prefix DIR      the same tree under DIR (a throwaway root, a package build):
#                                        paths inside the files stay /opt/..., no user, nothing enabled
#   --deps-from SITE_PACKAGES            take roomnav's dependencies from that site-packages directory
#                                        instead of installing them (offline; the tests use it)
# Running it again updates the software and the unit files; an existing roomnav.toml is kept.
set -euo pipefail
SRC=$(cd "$(dirname "$0")/.." && pwd)
PREFIX=""
DEPS_FROM=""
while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) PREFIX=${2:-}; [ -n "$PREFIX" ] || { echo "install.sh: --prefix needs a directory" >&2; exit 2; }; shift 2 ;;
    --deps-from) DEPS_FROM=${2:-}; [ -d "$DEPS_FROM" ] || { echo "install.sh: --deps-from needs a site-packages directory" >&2; exit 2; }; shift 2 ;;
    -h|--help) sed -n '2,10p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option '$1' (use --prefix DIR, --deps-from SITE_PACKAGES)" >&2; exit 2 ;;
  esac
done
PREFIX=${PREFIX%/}
ROOT_INSTALL=0
if [ -z "$PREFIX" ]; then
  [ "$(id -u)" -eq 0 ] || { echo "install.sh: installing into / needs root (or use --prefix DIR)" >&2; exit 2; }
  ROOT_INSTALL=1
fi
PY=${PYTHON:-python3}
"$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
  || { echo "install.sh: needs Python >= 3.11 (\$PYTHON or python3: $PY)" >&2; exit 2; }

OPT=$PREFIX/opt/roomnav
VENV=$OPT/venv
say() { echo "install.sh: $*"; }

# 1. The software, in its own virtual environment (the robot runs onnxruntime; no torch, no MuJoCo).
if [ -n "$DEPS_FROM" ]; then
  "$PY" -m venv --without-pip --clear "$VENV"
  site=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
  echo "$(cd "$DEPS_FROM" && pwd)" > "$site/roomnav-deps.pth"
  "$VENV/bin/python" -m pip install -q --no-deps --no-build-isolation --no-index "$SRC"
else
  [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
  "$VENV/bin/python" -m pip install -q "$SRC"
fi
install -D -m 0644 "$SRC/README.md" "$OPT/README.md"
install -D -m 0644 "$SRC/docs/service.md" "$OPT/docs/service.md"
say "roomnav $("$VENV/bin/python" -c 'import importlib.metadata as m; print(m.version("roomnav"))') in $VENV"

# 2. The service user: the serial adapter (dialout), the camera (video, plugdev).
if [ "$ROOT_INSTALL" -eq 1 ]; then
  for g in dialout video plugdev; do getent group "$g" > /dev/null || groupadd --system "$g"; done
  if ! getent passwd roomnav > /dev/null; then
    useradd --system --user-group --home-dir /var/lib/roomnav --no-create-home --shell /usr/sbin/nologin roomnav
    say "created user roomnav"
  fi
  usermod --append --groups dialout,video,plugdev roomnav
else
  say "skipped: user roomnav (a prefix install; create it on the robot: useradd --system --user-group roomnav)"
fi

# 3. Unit, CAN link, udev rules, configuration (an existing configuration is never overwritten).
install -D -m 0644 "$SRC/systemd/roomnav.service" "$PREFIX/etc/systemd/system/roomnav.service"
install -D -m 0644 "$SRC/systemd/80-can0.network" "$PREFIX/etc/systemd/network/80-can0.network"
install -D -m 0644 "$SRC/systemd/99-roomnav.rules" "$PREFIX/etc/udev/rules.d/99-roomnav.rules"
CONF=$PREFIX/etc/roomnav/roomnav.toml
if [ -e "$CONF" ]; then
  say "kept the existing $CONF"
else
  install -D -m 0640 "$SRC/systemd/roomnav.toml" "$CONF"
  [ "$ROOT_INSTALL" -eq 1 ] && chgrp roomnav "$CONF"
  say "installed $CONF (edit it for this robot; check it: roomnav config check $CONF)"
fi
"$VENV/bin/roomnav" config check "$CONF" > /dev/null

# 4. Enable: networkd brings can0 up with its bitrate, udev applies the rules, systemd starts roomnav.
if [ "$ROOT_INSTALL" -eq 1 ] && command -v systemctl > /dev/null && [ -d /run/systemd/system ]; then
  systemctl daemon-reload
  udevadm control --reload-rules && udevadm trigger --subsystem-match=usb --subsystem-match=tty || true
  systemctl enable systemd-networkd.service roomnav.service
  say "enabled roomnav.service (start it: systemctl start roomnav; follow it: journalctl -u roomnav -f)"
else
  say "skipped: enabling the unit ($([ -n "$PREFIX" ] && echo "a prefix install" || echo "systemd is not running here"))"
fi
say "done"
