#!/usr/bin/env bash
# Reproduce the shipped edge model (poselectr/assets/edge.pt, edge.int8.onnx) and its numbers in
# docs/RESULTS.md: render the validation and test scenes, train the edge preset (EfficientNet-Lite0
# from its ImageNet weights, crops rendered online, the point-matching loss, allocentric
# rotations), evaluate on the held-out test split, export fp32 + int8, run the parity suite.
# Training, six stages on 2 CPU cores, 571 min in all (each stage stops at its --time-budget or
# its --epochs; a stage stopped by a kill continues exactly with the same command plus --resume,
# RESUME=1 resumes all six):
#   1. 125 min from ImageNet weights (480,000 crops on the machine of docs/RESULTS.md; the budget
#      stopped it in epoch 26 of 30): the point-matching loss under the nearest rotation of the
#      output, plus the training-only coordinate head (--coord-weight 1.0: each cell of the
#      backbone's grid regresses the model point it sees; dropped from best.pt, never exported);
#   2. 25 min from stage 1's best weights (--init, fresh optimizer, no head), on new scenes
#      (--seed 1), at a low lr decaying fast, validating and keeping the exponential moving
#      average of the weights (--ema 0.999, ramped up from the restart: over its 3,600 steps the
#      decay reached 0.9975, an average of about the last 400): validation 37.2% after its first
#      epoch, 43.4% after its sixth; without the average the same stage read 41.8% at best, and
#      its epochs jumped by up to 3 points.
#   3. 140 min from stage 2's best weights (the model shipped on Dec 16; --init, fresh optimizer),
#      on new scenes (--seed 2), at lr 1.5e-4 x 0.9 per epoch, again with --ema 0.999 ramped up
#      from the restart: validation 39.3% after its first epoch (stage 2 ended at 43.4%), 52.6%
#      at best (epoch 29); the budget stopped it in epoch 31 of 34 (the model shipped on Dec 17).
#   4. 118 min from stage 3's best weights (--init, fresh optimizer), on new scenes (--seed 3),
#      stage 3's schedule and average, plus the stride-8 features (--fine-features: Lite0's
#      16x16 map, space to depth, a zero-initialised 1x1 projection into the token grid, so the
#      stage starts as exactly stage 3's model): validation 44.7% after its first epoch, 55.8% at
#      best (epoch 25); the budget stopped it in epoch 26 of 34 (the model shipped on Dec 18).
#   5. 85 min from stage 4's best weights at 160 px instead of 128 (--input-size 160: the head's
#      first layer, which reads the node grid, is resampled area-weighted from 4x4 to 5x5 nodes,
#      and the graph polynomials are the 5x5 grid's; everything else carries over), lr 1e-4 x 0.9,
#      --ema 0.999, new scenes (--seed 8): validation 48.0% after its first epoch, 56.6% at best
#      (epoch 10); the budget stopped it in epoch 12 of 12.
#   6. 78 min from stage 5's best weights, 160 px, lr 5e-5 x 0.9, new scenes (--seed 9), all 12
#      epochs: validation 57.1% after its first epoch, 58.7% at best (epoch 12). Stages 5 and 6
#      were checked on a separate 6,597-crop validation root before the test split was run
#      (docs/RESULTS.md, "The shipped edge model, Dec 20": stages 8 and 9 there).
# Then no training: `poselectr fit-depth` fits each object's off-axis depth bias (log z error =
# c0 + c1 |r|^2 in the estimated ray) on the separate validation root data/synth_val (2,200
# images of their own scenes, never the test split) into the checkpoint, whose exports carry it
# (docs/RESULTS.md, "An off-axis depth correction fitted on validation scenes"), and since Dec 21
# evening the box refinement (`runtime/box_fit.py`: a quarter of the translation from fitting
# the object's projected outline to the detection box's sides, its per-object scale bias fitted
# on the same root; docs/RESULTS.md, "The box refinement"), and since Dec 21 night the paint
# check (`--paint-check`, `runtime/paint_check.py`: of the dumbbell's spins about its bar, the one
# whose paint matches the crop; kept per object where it gains on both halves of that root;
# docs/RESULTS.md, "Near-symmetries told apart by paint").
# int8: the default portable weights (uint8 for GEMM layers, int8 depthwise), exact on x86-64
# with or without VNNI and on ARM; each activation's range clipped to its least rounding error
# (MSE) on 256 calibration crops of the training split; the convolutions' weights
# rounded by GPTQ layer after layer against the int8 graph's own inputs, biases corrected, the
# residual adds in float, and no quantization where int8 computes nothing (image input,
# products only float ops read): the export defaults since Dec 21.
# Parity gate: the whole test split, not a subset of 800 crops. int8 moves a few percent of
# the crops across the 0.1 d threshold each way, so on 800 crops the net change has a 95%
# interval of about +-1.5 points, wider than the 1-point gate; on the whole split it is
# about +-0.9. (Decided on Dec 19 from that interval, before the next model was scored.)
set -euo pipefail
cd "$(dirname "$0")/.."
P=.venv/bin/poselectr
# 400 images of validation scenes (the train split: online training never reads it) and the
# benchmark's 800-image test split (its own seed stream, never used for any choice).
[ -f data/synth/synth_info.json ] || $P synth --preset benchmark --train-images 400 --test-images 800 \
  --out data/synth --workers 2
$P train --data data/synth --preset edge --online 19200 --epochs 30 --steps-per-epoch 600 \
  --lr 5e-4 --lr-decay 0.9 --patience 0 --workers 1 --threads 2 --val-limit 600 \
  --coord-weight 1.0 --time-budget 125 --out runs/edge ${RESUME:+--resume}
$P train --data data/synth --preset edge --online 19200 --epochs 7 --steps-per-epoch 600 \
  --lr 8e-5 --lr-decay 0.8 --patience 0 --workers 1 --threads 2 --val-limit 600 \
  --init runs/edge/best.pt --seed 1 --ema 0.999 --time-budget 25 --out runs/edge2 ${RESUME:+--resume}
$P train --data data/synth --preset edge --online 19200 --epochs 34 --steps-per-epoch 600 \
  --lr 1.5e-4 --lr-decay 0.9 --patience 0 --workers 1 --threads 2 --val-limit 600 \
  --init runs/edge2/best.pt --seed 2 --ema 0.999 --time-budget 140 --out runs/edge3 ${RESUME:+--resume}
$P train --data data/synth --preset edge --online 19200 --epochs 34 --steps-per-epoch 600 \
  --lr 1.5e-4 --lr-decay 0.9 --patience 0 --workers 1 --threads 2 --val-limit 600 --fine-features \
  --init runs/edge3/best.pt --seed 3 --ema 0.999 --time-budget 118 --out runs/edge4 ${RESUME:+--resume}
$P train --data data/synth --preset edge --input-size 160 --online 9600 --epochs 12 --steps-per-epoch 300 \
  --lr 1e-4 --lr-decay 0.9 --patience 0 --workers 1 --threads 2 --val-limit 600 --fine-features \
  --init runs/edge4/best.pt --seed 8 --ema 0.999 --time-budget 85 --out runs/edge8 ${RESUME:+--resume}
$P train --data data/synth --preset edge --input-size 160 --online 9600 --epochs 12 --steps-per-epoch 300 \
  --lr 5e-5 --lr-decay 0.9 --patience 0 --workers 1 --threads 2 --val-limit 600 --fine-features \
  --init runs/edge8/best.pt --seed 9 --ema 0.999 --time-budget 100 --out runs/edge9 ${RESUME:+--resume}
[ -f data/synth_val/synth_info.json ] || $P synth --preset benchmark --train-images 2200 --test-images 0 \
  --seed 11 --out data/synth_val --workers 2
$P fit-depth --checkpoint runs/edge9/best.pt --data data/synth_val --split train --paint-check \
  --out runs/edge9/best.depth.pt
$P eval --checkpoint runs/edge9/best.depth.pt --data data/synth --split test --out runs/edge9/eval
mkdir -p poselectr/assets
cp runs/edge9/best.depth.pt poselectr/assets/edge.pt
$P export --checkpoint poselectr/assets/edge.pt --out poselectr/assets/edge.onnx --dynamic-batch \
  --int8 --calib data/synth --calib-split train --calib-samples 256 --calib-method "${CALIB_METHOD:-mse}" \
  --models data/synth
$P parity --checkpoint poselectr/assets/edge.pt --onnx poselectr/assets/edge.onnx \
  --int8 poselectr/assets/edge.int8.onnx --data data/synth --split test \
  --max-add-drop 1.0 --max-drift-mm 0.01 --out runs/edge9/parity
# the same model decoded from five crops per box (`--test-time-crops 5`, docs/RESULTS.md,
# "Test-time crops": 71.5% on the test split; the parity command above with the same flag gives
# the int8 drift of the averaged poses, 1.05 mm)
$P eval --checkpoint poselectr/assets/edge.pt --data data/synth --split test --test-time-crops 5 \
  --out runs/edge9/eval_tta
# and from four crops per box, the box turned by 0/90/180/270 deg (`--test-time-crops 4`,
# docs/RESULTS.md, "Turned test-time crops": 74.7% on the test split)
$P eval --checkpoint poselectr/assets/edge.pt --data data/synth --split test --test-time-crops 4 \
  --out runs/edge9/eval_turns
