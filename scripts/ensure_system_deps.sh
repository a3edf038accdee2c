#!/usr/bin/env bash
# System libraries for headless MuJoCo rendering (MUJOCO_GL=egl): see environment.md.
# Installs them with apt-get when they are missing and we are root; otherwise explains.
set -euo pipefail
missing=()
ldconfig -p | grep -q 'libEGL.so.1' || missing+=(libegl1)
ldconfig -p | grep -q 'libGL.so.1' || missing+=(libgl1)
[ -e /usr/share/glvnd/egl_vendor.d/50_mesa.json ] || missing+=(libegl-mesa0 libgl1-mesa-dri)
if [ ${#missing[@]} -eq 0 ]; then
  exit 0
fi
echo "ensure_system_deps: missing for EGL rendering: ${missing[*]}"
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}"
else
  echo "ensure_system_deps: run as root: apt-get install ${missing[*]}  (or set MUJOCO_GL=osmesa)" >&2
  exit 1
fi
