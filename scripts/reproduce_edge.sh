#!/usr/bin/env bash
# Reproduce the shipped edge model (poselectr/assets/) and the numbers in docs/RESULTS.md:
# render the benchmark, train the edge preset, evaluate, export fp32 + int8, run the parity suite.
# About 13 min of rendering and ~45-80 min of training on 2 CPU cores (7 x 600 steps of 32 crops).
# The shipped run was interrupted (a 65-min budget) and resumed with --resume; resume is exact.
set -euo pipefail
cd "$(dirname "$0")/.."
P=.venv/bin/poselectr
[ -f data/synth/synth_info.json ] || $P synth --preset benchmark --out data/synth --workers 2
$P train --data data/synth --preset edge --out runs/edge --epochs 7 --steps-per-epoch 600 \
  --lr 5e-4 --lr-decay 0.7 --patience 3 --workers 1 --threads 2 --val-limit 600
$P eval --checkpoint runs/edge/best.pt --data data/synth --split test --out runs/edge/eval
mkdir -p poselectr/assets
cp runs/edge/best.pt poselectr/assets/edge.pt
$P export --checkpoint poselectr/assets/edge.pt --out poselectr/assets/edge.onnx --dynamic-batch \
  --int8 --calib data/synth --calib-split train --calib-samples 256 --calib-method "${CALIB_METHOD:-minmax}"
$P parity --checkpoint poselectr/assets/edge.pt --onnx poselectr/assets/edge.onnx \
  --int8 poselectr/assets/edge.int8.onnx --data data/synth --split test --limit 800 \
  --max-add-drop 1.0 --max-drift-mm 0.01 --out runs/edge/parity
