# Sourced by the setup scripts: `ensure_gl_libs NAME` installs the Mesa libraries for offscreen MuJoCo
# rendering (osmesa, egl) with apt-get, as root or through sudo, when they are missing, and a C compiler
# (the torque-driven arms' control step, rocoda_torch/sim/osc_native.c, is compiled on first use).
GL_PACKAGES="libosmesa6 libegl1 libegl-mesa0 libgl1-mesa-dri"

gl_libs_present() {
  command -v cc >/dev/null || command -v gcc >/dev/null || return 1
  if command -v dpkg-query >/dev/null; then
    for p in $GL_PACKAGES; do
      dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' || return 1
    done
    return 0
  fi
  ldconfig -p 2>/dev/null | grep -q 'libOSMesa.so' && ldconfig -p 2>/dev/null | grep -q 'libEGL.so'
}

ensure_gl_libs() {
  gl_libs_present && return 0
  echo "$1: installing the system GL libraries for offscreen rendering (osmesa, egl) and a C compiler"
  local sudo=""
  if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null; then sudo="sudo"; else
      echo "$1: need root (or sudo) to install $GL_PACKAGES" >&2; return 1
    fi
  fi
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq $GL_PACKAGES gcc libc6-dev >/dev/null
}
