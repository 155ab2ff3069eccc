#!/usr/bin/env bash
# Reproduce the shipped LM-O model (poselectr/assets/lmo.pt, lmo.onnx, lmo.int8.onnx) and its
# numbers in docs/RESULTS.md: render validation and held-out test scenes of the 8 LM-O meshes
# with the lmo scene distribution (LM-O's depths and viewpoints, clutter, photo backgrounds,
# highlights, camera effects), train the edge preset on crops of those scenes rendered online,
# starting from the built-in edge model's weights (all but its per-object output layer),
# evaluate on the held-out test split, export fp32 + int8 and run the parity suite.
# Training, five stages on 2 CPU cores (--time-budget stops a stage earlier on a slower machine;
# the same command plus --resume, or RESUME=1 for all, continues exactly):
#   1. 19 epochs x 600 steps x 32 crops from the built-in edge model of Dec 15, ~125 min;
#   2. from stage 1's best weights (--init, fresh optimizer), 19 more epochs on new scenes
#      (--seed 1), ~105 min;
#   3. from stage 2's best weights, 16 more epochs on new scenes (--seed 2) at lr 2e-4 x 0.9
#      per epoch, ~112 min;
#   4. from stage 3's best weights, 16 more epochs on new scenes (--seed 3) at lr 1e-4 x 0.9,
#      the training scenes rendered with meshes decimated to 4,000 faces (validation and test
#      images keep the full meshes), ~77 min;
#   5. from stage 4's best weights, 16 more epochs on new scenes (--seed 4) at lr 1e-4 x 0.88 with
#      the training-only coordinate head (--coord-weight 1.0), decimated meshes, ~90 min.
# Then no training: `poselectr fit-depth` fits each object's off-axis depth bias (log z error =
# c0 + c1 |r|^2 in the estimated ray) on the separate validation root data/lmo_val (400 images of
# their own scenes, never the test split) into the checkpoint, whose exports carry it
# (docs/RESULTS.md, "The shipped LM-O model, Dec 21"), and since the evening also the box
# refinement's per-object scale bias (`--box-weight`, default 0.25; docs/RESULTS.md, "The box
# refinement": 44.0 -> 46.7% on test). int8: the export defaults (portable
# weights, sequential GPTQ rounding, residual adds and boundaries in float) but MinMax activation
# ranges: the shipped lmo.int8.onnx predates the MSE ranges default (on validation an earlier,
# not reproducible version of them took its drift from 2.10 to 1.86 mm; the file is not
# re-exported yet), with the meshes' outlines for the tracker.
# LMO_MODELS points at a BOP models folder of LM-O (default: the copy beside this project).
# Parity gate: the whole test split, not a subset of 800 crops. int8 moves a few percent of
# the crops across the 0.1 d threshold each way, so on 800 crops the net change has a 95%
# interval of about +-1.5 points, wider than the 1-point gate; on the whole split it is
# about +-0.9. (Decided on Dec 19 from that interval, before the next model was scored.)
set -euo pipefail
cd "$(dirname "$0")/.."
P=.venv/bin/poselectr
LMO_MODELS=${LMO_MODELS:-../shared/datasets/lmo/models}
NAMES=ape,can,cat,driller,duck,eggbox,glue,holepuncher
# 400 images of validation scenes (the train split: online training never reads it) and 400 of
# held-out test scenes (their own seed stream, never used for any choice).
# Stage 1 started from the edge model shipped at commit b562dc8 (Dec 15; the built-in edge model
# shipped since is another one): take that file from the history.
EDGE_INIT=runs/edge_b562dc8.pt
mkdir -p runs
[ -f "$EDGE_INIT" ] || git show b562dc8:poselectr/assets/edge.pt > "$EDGE_INIT"
[ -f data/lmo/synth_info.json ] || $P synth --preset lmo --models "$LMO_MODELS" --names $NAMES \
  --train-images 400 --test-images 400 --images-per-scene 200 --seed 0 --out data/lmo \
  --contact-sheet docs/lmo_contact_sheet.png
$P train --data data/lmo --preset edge --online 19200 --epochs 19 --steps-per-epoch 600 \
  --lr 5e-4 --lr-decay 0.87 --patience 0 --workers 1 --threads 2 --val-limit 600 \
  --init "$EDGE_INIT" --time-budget 125 --out runs/lmo ${RESUME:+--resume}
$P train --data data/lmo --preset edge --online 19200 --epochs 19 --steps-per-epoch 600 \
  --lr 3e-4 --lr-decay 0.87 --patience 0 --workers 1 --threads 2 --val-limit 600 \
  --init runs/lmo/best.pt --seed 1 --time-budget 105 --out runs/lmo2 ${RESUME:+--resume}
$P train --data data/lmo --preset edge --online 19200 --epochs 16 --steps-per-epoch 600 \
  --lr 2e-4 --lr-decay 0.9 --patience 0 --workers 1 --threads 2 --val-limit 600 \
  --init runs/lmo2/best.pt --seed 2 --time-budget 112 --out runs/lmo3 ${RESUME:+--resume}
$P train --data data/lmo --preset edge --online 19200 --epochs 16 --steps-per-epoch 600 \
  --lr 1e-4 --lr-decay 0.9 --patience 0 --workers 1 --threads 2 --val-limit 600 \
  --init runs/lmo3/best.pt --seed 3 --online-max-faces 4000 --time-budget 115 --out runs/lmo4 ${RESUME:+--resume}
$P train --data data/lmo --preset edge --online 19200 --epochs 16 --steps-per-epoch 600 \
  --lr 1e-4 --lr-decay 0.88 --patience 0 --workers 1 --threads 2 --val-limit 600 \
  --init runs/lmo4/best.pt --seed 4 --online-max-faces 4000 --coord-weight 1.0 \
  --time-budget 106 --out runs/lmo5 ${RESUME:+--resume}
[ -f data/lmo_val/synth_info.json ] || $P synth --preset lmo --models "$LMO_MODELS" --names $NAMES \
  --train-images 400 --test-images 0 --images-per-scene 200 --seed 12 --out data/lmo_val --workers 2
$P fit-depth --checkpoint runs/lmo5/best.pt --data data/lmo_val --split train --out runs/lmo5/best.depth.pt
$P eval --checkpoint runs/lmo5/best.depth.pt --data data/lmo --split test --targets test_targets_bop19.json \
  --out runs/lmo5/eval
mkdir -p poselectr/assets
cp runs/lmo5/best.depth.pt poselectr/assets/lmo.pt
$P export --checkpoint poselectr/assets/lmo.pt --out poselectr/assets/lmo.onnx --dynamic-batch \
  --int8 --calib data/lmo --calib-split train --calib-samples 256 --models data/lmo --calib-method minmax
$P eval --model poselectr/assets/lmo.int8.onnx --data data/lmo --split test \
  --targets test_targets_bop19.json --out runs/lmo5/eval_int8
$P parity --checkpoint poselectr/assets/lmo.pt --onnx poselectr/assets/lmo.onnx \
  --int8 poselectr/assets/lmo.int8.onnx --data data/lmo --split test \
  --max-add-drop 1.0 --max-drift-mm 0.01 --out runs/lmo5/parity
