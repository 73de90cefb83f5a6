#!/usr/bin/env bash
# Installs everything rocoda-torch needs on a fresh machine: the system GL libraries for offscreen MuJoCo
# rendering, a virtual environment in .venv, PyTorch and the package with its dev extras.
# Safe to run again: each part is skipped when it is already in place.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
VENV=${VENV:-.venv}

# shellcheck source=scripts/gl_libs.sh
. scripts/gl_libs.sh
ensure_gl_libs setup

if [ ! -x "$VENV/bin/python" ]; then
  echo "setup: creating $VENV"
  "$PYTHON" -m venv "$VENV"
fi
PIP="$VENV/bin/python -m pip"

# The torch/torchvision pair known to work together on this kind of machine (see docs/install.md).
case "$(uname -m)" in
  x86_64) TORCH_PINS="torch==2.14.1 torchvision==0.29.1" ;;
  aarch64|arm64) TORCH_PINS="torch==2.9.1 torchvision==0.24.1" ;;
  *) TORCH_PINS="torch torchvision" ;;
esac

stamp="$VENV/.rocoda-setup-$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -c1-16)"
if [ ! -f "$stamp" ]; then
  echo "setup: installing Python packages into $VENV (the first time takes a few minutes)"
  $PIP install -q --upgrade pip
  $PIP install -q $TORCH_PINS
  $PIP install -q -e ".[dev,distributed]"
  # robosuite's asset files (meshes, textures) for scenes of robosuite / MimicGen / LIBERO datasets; its
  # code needs mujoco 3.3.7 and is never imported here (robosuite itself lives in .venv-robosuite).
  $PIP install -q --no-deps robosuite==1.5.2
  "$VENV/bin/python" -c "import torch, torchvision, kornia, mujoco, pytorch_kinematics, h5py, ray; print('setup: ok, torch', torch.__version__, 'mujoco', mujoco.__version__)"
  rm -f "$VENV"/.rocoda-setup-*
  touch "$stamp"
fi

# robosuite itself, in its own environment: the tests let it judge the files rocoda writes.
if [ "${ROCODA_SKIP_ROBOSUITE:-0}" != "1" ]; then
  bash scripts/setup_robosuite_venv.sh
fi
