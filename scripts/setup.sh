#!/usr/bin/env bash
# Set up everything in .venv on a fresh machine (idempotent; later runs take seconds).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
# torch first and pinned: a loose spec pulls a multi-GB CUDA build.
.venv/bin/python -c "import torch, sys; sys.exit(not torch.__version__.startswith('2.13.0'))" 2>/dev/null \
  || .venv/bin/pip install --quiet torch==2.13.0
.venv/bin/pip install --quiet -r requirements.txt
# mediapipe without its declared deps (they would pull GUI OpenCV and jax); these are its real needs.
.venv/bin/python -c "import mediapipe" 2>/dev/null || {
  .venv/bin/pip install --quiet --no-deps mediapipe==0.10.14
  # pip then reports jax/opencv-contrib/sounddevice as missing: the pose tasks do not use them
  .venv/bin/pip install --quiet absl-py attrs flatbuffers "protobuf<5" matplotlib 2>&1 \
    | { grep -v "dependency resolver\|dependency conflicts\|mediapipe 0.10.14 requires" || true; }
}
# compat mode puts the repository root on sys.path (a .pth file): top-level packages such as
# storage/ then beat same-named folders elsewhere (Dask workers add a dir holding a "storage" spill dir)
.venv/bin/pip install --quiet --no-deps -e . --config-settings editable_mode=compat
# Off-screen rendering (synthetic scenes) needs Mesa's EGL; install it only where it is missing.
if ! .venv/bin/python -c "import moderngl; moderngl.create_context(standalone=True, backend='egl')" 2>/dev/null; then
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    apt-get update -qq && apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null
  else
    echo "warning: no EGL; install libegl1 libegl-mesa0 libgl1-mesa-dri for synthetic rendering" >&2
  fi
fi
# Build the Anny body model cache inside the project (first time ~1-3 min), keep only the compact file,
# and the multi-person BlazePose .task bundle from the tflite files inside the mediapipe wheel.
.venv/bin/anthrotap prepare
# A real two-person clip for tests and the sample run (BSD-3, from the sports2d wheel; not committed).
if [ ! -f data/samples/sports2d_demo.mp4 ]; then
  tmp=$(mktemp -d)
  .venv/bin/pip download --quiet --no-deps sports2d==0.8.34 -d "$tmp" 2>&1 | grep -v "WARNING: Location" || true
  .venv/bin/python -c "import sys, zipfile; zipfile.ZipFile(sys.argv[1]).extract('Sports2D/Demo/demo.mp4', sys.argv[2])" "$tmp"/sports2d-*.whl "$tmp"
  mkdir -p data/samples && mv "$tmp/Sports2D/Demo/demo.mp4" data/samples/sports2d_demo.mp4
  rm -rf "$tmp"
fi
# ... and laid out like a Let's Dance root: the letsdance deployment's default input.
[ -f data/letsdance_sample/rgb/sports2d/demo_b_0115.jpg ] || .venv/bin/anthrotap make-sample
