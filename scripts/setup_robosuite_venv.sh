#!/usr/bin/env bash
# Creates a separate virtual environment with robosuite 1.5.2 for recording and checking the robosuite test
# fixtures (scripts/record_robosuite_fixture.py, scripts/robosuite_check.py). robosuite 1.5.2 needs
# mujoco 3.3.7 and numpy<2, which clash with the project's .venv, so it never goes there.
# Path: $ROBOSUITE_VENV (default .venv-robosuite). Safe to run again: a stamp file skips the install.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
VENV=${ROBOSUITE_VENV:-.venv-robosuite}
PINS="robosuite==1.5.2 mujoco==3.3.7 numpy<2 h5py"

# shellcheck source=scripts/gl_libs.sh
. scripts/gl_libs.sh
ensure_gl_libs setup_robosuite_venv

if [ ! -x "$VENV/bin/python" ]; then
  "$PYTHON" -m venv "$VENV"
fi
stamp="$VENV/.robosuite-setup-$(printf '%s' "$PINS" | cat - scripts/setup_robosuite_venv.sh | sha256sum | cut -c1-16)"
if [ ! -f "$stamp" ]; then
  "$VENV/bin/python" -m pip install -q --upgrade pip
  # shellcheck disable=SC2086
  "$VENV/bin/python" -m pip install -q $PINS
  rm -f "$VENV"/.robosuite-setup-*
  touch "$stamp"
fi
# One line on success; the import's own output (robosuite logs warnings about macros) only when it fails.
log=$(mktemp)
if ! MUJOCO_GL=${MUJOCO_GL:-egl} "$VENV/bin/python" -c "
import robosuite, mujoco, numpy, h5py
print('setup_robosuite_venv: ok,', '$VENV', 'robosuite', robosuite.__version__, 'mujoco', mujoco.__version__,
      'numpy', numpy.__version__, 'h5py', h5py.__version__)
" 2>"$log"; then
  cat "$log" >&2; rm -f "$log"; exit 1
fi
rm -f "$log"
