#!/usr/bin/env bash
# Set up poselectr in ./.venv on a fresh machine: CPU PyTorch, then the package with all extras.
# PyTorch: a CPU wheel already on this machine's disk wins (no multi-GB CUDA download); otherwise
# PyTorch's CPU index; set POSELECTR_TORCH="torch" (or any pip spec) to choose yourself.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
PIP=".venv/bin/python -m pip"
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  if [ -n "${POSELECTR_TORCH:-}" ]; then
    $PIP install "$POSELECTR_TORCH"
  elif ls /opt/wheels/torch-*+cpu-*.whl >/dev/null 2>&1; then
    $PIP install --no-index --find-links /opt/wheels "$(ls /opt/wheels/torch-*+cpu-*.whl | head -1 | sed -E 's#.*/torch-([^-]+)-.*#torch==\1#')" \
      || $PIP install torch==2.13.0
  else
    $PIP install torch --index-url https://download.pytorch.org/whl/cpu || $PIP install torch
  fi
fi
$PIP install -e ".[all]"
# Headless OpenGL (Mesa EGL) for the synthetic renderer, when we may install system packages.
if ! ldconfig -p 2>/dev/null | grep -q libEGL_mesa; then
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    (apt-get update -qq && apt-get install -y -qq libegl1 libgl1-mesa-dri libegl-mesa0) >/dev/null \
      || echo "warning: could not install Mesa EGL; 'poselectr synth' needs libegl1 libgl1-mesa-dri libegl-mesa0" >&2
  else
    echo "note: install Mesa EGL (libegl1 libgl1-mesa-dri libegl-mesa0) for 'poselectr synth'" >&2
  fi
fi
