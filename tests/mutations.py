"""Mutation run: prove that the test suite catches specific, hand-written bugs.

A *mutant* is a copy of the code with one known bug put in by a minimal text edit: `old`, a
snippet that must occur exactly once in `path`, is replaced by `new`. For each mutant the
named tests run against the mutated code; the mutant is *killed* when they fail (pytest exits
1) and *survives* when they pass, which means the suite would not notice that bug. A mutant
whose `old` no longer occurs exactly once is *stale*: the code moved on and the mutant must
be updated with it, so a stale mutant fails the run too.

The work happens in a temporary copy of the repository (the git-tracked files plus untracked
files that git does not ignore), so the working tree is never touched. Each mutated file is
restored after its run.

Usage (from the repository root; takes several minutes, some mutants run training or the
benchmark end to end):

    .venv/bin/python tests/mutations.py                  # every mutant
    .venv/bin/python tests/mutations.py --only a,b       # just these
    .venv/bin/python tests/mutations.py --list           # what the mutants are, nothing run
    .venv/bin/python tests/mutations.py --baseline       # first check the tests pass unmutated

Exit status: 0 when every mutant was killed; 1 when any survived, was stale or errored.

Not a pytest module (no test_* functions, and pytest only collects test_*.py files).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

TIMEOUT_S = 600  # per mutant
PACKAGES = ("poselectr", "runtime", "export", "calibration", "viz", "bench")


@dataclass(frozen=True)
class Mutant:
    """One hand-written bug.

    Attributes:
        name: short identifier (for --only and the report).
        path: file to mutate, relative to the repository root.
        old: snippet that occurs exactly once in `path`.
        new: what replaces it (the bug).
        tests: pytest node ids or files that must catch the bug, run in this order with -x.
        why: the bug in words.
    """

    name: str
    path: str
    old: str
    new: str
    tests: list[str]
    why: str


@dataclass(frozen=True)
class Outcome:
    mutant: Mutant
    status: str  # "killed", "SURVIVED", "error" or "stale"
    seconds: float
    detail: str  # the failing test (killed), or what went wrong (error, stale)


MUTANTS: list[Mutant] = [
    Mutant(
        "dataset-bgr-crops",
        "poselectr/data/dataset.py",
        "crop = cv2.cvtColor(runtime_crop(img, box, S), cv2.COLOR_BGR2RGB)",
        "crop = runtime_crop(img, box, S)",
        ["tests/poselectr/data/test_pose_dataset.py"],
        "training crops stay BGR while the runtime feeds RGB",
    ),
    Mutant(
        "head-by-batch-position",
        "poselectr/models/head.py",
        "idx = obj_index.reshape(b, 1, 1).expand(b, 1, 12)",
        "idx = torch.arange(b, device=x.device).reshape(b, 1, 1).expand(b, 1, 12)",
        ["tests/poselectr/models/test_poselectr_model.py"],
        "the object-aware head picks outputs by batch position instead of by object id",
    ),
    Mutant(
        "eval-symmetric-with-add",
        "poselectr/evaluate.py",
        "e = e_adds if o.symmetric else e_add",
        "e = e_add",
        ["tests/poselectr/test_evaluate.py"],
        "symmetric objects are scored with ADD instead of ADD-S",
    ),
    Mutant(
        "calib-reader-zeros",
        "export/quantize.py",
        "feed = {INPUT_IMAGE: self.images[sl].astype(np.float32),",
        "feed = {INPUT_IMAGE: np.zeros_like(self.images[sl], dtype=np.float32),",
        ["tests/export/test_export_onnx.py"],
        "the calibration reader (ArrayReader.get_next) feeds zeros instead of the images",
    ),
    Mutant(
        "parity-drift-self",
        "export/parity.py",
        "            metrics.add(b.R_est, b.t_est, a.R_est, a.t_est, points[a.obj_id]) * 1000.0,\n"
        "            metrics.rotation_error_deg(b.R_est, a.R_est),\n"
        "            metrics.translation_error(b.t_est, a.t_est) * 1000.0,",
        "            metrics.add(a.R_est, a.t_est, a.R_est, a.t_est, points[a.obj_id]) * 1000.0,\n"
        "            metrics.rotation_error_deg(a.R_est, a.R_est),\n"
        "            metrics.translation_error(a.t_est, a.t_est) * 1000.0,",
        ["tests/export/test_parity.py"],
        "drift() compares the reference with itself",
    ),
    Mutant(
        "parity-gate-always-passes",
        "export/parity.py",
        'ok = -e["accuracy_change"] <= gates.max_add_drop',
        "ok = True",
        ["tests/export/test_parity.py"],
        "the accuracy-drop gate of run_parity always passes",
    ),
    Mutant(
        "accuracy-aware-ranking-reversed",
        "export/accuracy_aware.py",
        "return sorted(worst.items(), key=lambda x: x[1])",
        "return sorted(worst.items(), key=lambda x: x[1], reverse=True)",
        ["tests/export/test_accuracy_aware.py"],
        "nodes ranked best first, so the least damaged nodes fall back to float first",
    ),
    Mutant(
        "calib-set-ignores-boxes",
        "export/calib_set.py",
        "box = None if det[1] is None else [det[1]]",
        "box = None",
        ["tests/export/test_calib_set.py"],
        "calibration crops ignore the detection boxes and crop the whole frame",
    ),
    Mutant(
        "undistort-full-size-k",
        "runtime/preprocess.py",
        "                cam.K, cam.dist, None, cam.K, (w, h), cv2.CV_16SC2)",
        "                self.intrinsics.K, cam.dist, None, self.intrinsics.K, (w, h), cv2.CV_16SC2)",
        ["tests/runtime/test_runtime_preprocess.py"],
        "remap tables built from the full-resolution K instead of the intrinsics scaled to the frame",
    ),
    Mutant(
        "crop-undistort-full-size-k",
        "runtime/preprocess.py",
        "K_crop = np.vstack([A, [0.0, 0.0, 1.0]]) @ cam.K\n"
        "        m1, m2 = cv2.initUndistortRectifyMap(cam.K, cam.dist,",
        "K_crop = np.vstack([A, [0.0, 0.0, 1.0]]) @ self.intrinsics.K\n"
        "        m1, m2 = cv2.initUndistortRectifyMap(self.intrinsics.K, cam.dist,",
        ["tests/runtime/test_runtime_preprocess.py"],
        "crops undistorted with the full-resolution K instead of the intrinsics scaled to the frame",
    ),
    Mutant(
        "crop-undistort-no-frame-edge",
        "runtime/preprocess.py",
        "        if (x0, y0, x1, y1) != (0, 0, size, size):",
        "        if False:",
        ["tests/runtime/test_runtime_preprocess.py"],
        "crop pixels beyond the undistorted frame show what the lens polynomial maps there, not black",
    ),
    Mutant(
        "sparsemax-steps-maximum",
        "poselectr/layers/sparsemax.py",
        "        if bool(((tau - exact).abs() <= tol).all()):\n"
        "            return step",
        "        if bool(((tau - exact).abs() <= tol).all()):\n"
        "            return max_steps or n",
        ["tests/poselectr/layers/test_sparsemax.py"],
        "fixed_point_steps returns the maximum step count instead of the fewest that are exact",
    ),
    Mutant(
        "train-no-ddp-wrap",
        "poselectr/train.py",
        "ddp_model = torch.nn.parallel.DistributedDataParallel(model)",
        "ddp_model = model",
        ["tests/poselectr/test_train.py::test_torchrun_two_cpu_processes"],
        "no DDP wrap under torchrun: gradients are never averaged, the ranks drift apart",
    ),
    Mutant(
        "epoch-order-no-sharding",
        "poselectr/train.py",
        "return perm[self.rank * per_rank:(self.rank + 1) * per_rank]",
        "return perm[:per_rank]",
        ["tests/poselectr/test_train.py::test_torchrun_two_cpu_processes",
         "tests/poselectr/test_train.py::test_epoch_order_shards_disjoint_halves_and_resumes_mid_epoch"],
        "EpochOrder.order does not shard: every rank reads rank 0's shard",
    ),
    Mutant(
        "bench-paired-ratio-inverted",
        "bench/stats.py",
        'a["round_medians"][i] / b["round_medians"][i]',
        'b["round_medians"][i] / a["round_medians"][i]',
        ["tests/benchmarks/test_bench.py"],
        "paired_ratio computes b / a instead of a / b",
    ),
    Mutant(
        "bench-target-met-flipped",
        "bench/report.py",
        'met = None if value is None else bool(value <= target if better == "<=" else value >= target)',
        'met = None if value is None else not (value <= target if better == "<=" else value >= target)',
        ["tests/benchmarks/test_bench.py"],
        "a bench target's `met` flag says the opposite of its value and goal",
    ),
    Mutant(
        "bop-csv-r-transposed",
        "runtime/metrics.py",
        'R = " ".join(f"{v:.6f}" for v in np.reshape(r["R"], 9))',
        'R = " ".join(f"{v:.6f}" for v in np.reshape(np.transpose(r["R"]), 9))',
        ["tests/runtime/test_metrics.py"],
        "the BOP csv writer writes R transposed (column-major)",
    ),
    Mutant(
        "adds-nearest-reversed",
        "runtime/metrics.py",
        "return float(cKDTree(est).query(gt, k=1)[0].mean())",
        "return float(cKDTree(gt).query(est, k=1)[0].mean())",
        ["tests/runtime/test_metrics.py"],
        "ADD-S takes each estimated point's nearest ground-truth point (the reverse of BOP's adi)",
    ),
    Mutant(
        "adds-fallback-is-add",
        "runtime/metrics.py",
        "total += np.linalg.norm(g - est[d2.argmin(axis=1)], axis=1).sum()",
        "total += np.linalg.norm(g - est[start:start + chunk], axis=1).sum()",
        ["tests/runtime/test_metrics.py"],
        "without scipy, ADD-S pairs each point with its own image, which is ADD",
    ),
    Mutant(
        "cli-rerun-no-poses",
        "runtime/commands/run.py",
        "frame.index, pipeline.last_image, pipeline.last_K, valid, meta.objects,",
        "frame.index, pipeline.last_image, pipeline.last_K, [], meta.objects,",
        ["tests/runtime/test_runtime_cli.py::test_rerun_recording"],
        "the Rerun logger is handed no poses",
    ),
    Mutant(
        "pose-loss-no-translation",
        "poselectr/losses.py",
        "    trans = (pred[:, 9:] - target[:, 9:]).pow(2).sum(dim=1).mean()\n"
        "    loss = eta_rotation * rot + eta_translation * trans",
        "    trans = (pred[:, 9:] - target[:, 9:]).pow(2).sum(dim=1).mean()\n"
        "    loss = eta_rotation * rot",
        ["tests/poselectr/test_losses.py"],
        "pose_loss (the paper's loss) drops its translation term",
    ),
    Mutant(
        "train-never-stops-early",
        "poselectr/train.py",
        "if tc.early_stop_patience and stale >= tc.early_stop_patience:",
        "if False:",
        ["tests/poselectr/test_train.py::test_early_stopping_and_lr_decay"],
        "early stopping never stops (the patience check is disabled)",
    ),
    Mutant(
        "train-no-lr-decay",
        "poselectr/train.py",
        "        sched.step()\n"
        "        train_time = time.perf_counter() - t_epoch",
        "        train_time = time.perf_counter() - t_epoch",
        ["tests/poselectr/test_train.py::test_early_stopping_and_lr_decay"],
        "the learning rate never decays (sched.step() is not called)",
    ),
    Mutant(
        "quantize-methods-fall-back-to-minmax",
        "export/quantize.py",
        "            quantize_static(str(pre), str(q), ArrayReader(images, obj_index, geometry=geometry),",
        "            calib, cache = CalibrationMethod.MinMax, None\n"
        "            quantize_static(str(pre), str(q), ArrayReader(images, obj_index, geometry=geometry),",
        ["tests/export/test_export_onnx.py::test_percentile_and_entropy_clip_the_tails_minmax_keeps"],
        "percentile and entropy calibration silently quantize with MinMax ranges "
        "(the result still names the method asked for)",
    ),
    Mutant(
        "so3-backward-differences",
        "poselectr/geometry.py",
        "denom = (s.unsqueeze(-1) + s.unsqueeze(-2)).clamp_min(1e-6)",
        "denom = (s.unsqueeze(-1) - s.unsqueeze(-2)).clamp_min(1e-6)",
        ["tests/poselectr/test_geometry.py"],
        "_SpecialOrthogonalize.backward divides by differences instead of sums of singular values",
    ),
    Mutant(
        "pm-loss-ignores-projection",
        "poselectr/losses.py",
        "R_hat = project_to_so3(raw) if self.project_rotation else raw",
        "R_hat = raw",
        ["tests/poselectr/test_losses.py"],
        "PointMatchingLoss ignores project_rotation: points always match under the raw output",
    ),
    Mutant(
        "tracking-no-velocity",
        "runtime/tracking.py",
        "            nxt = measured + (measured - tr.measured) if cfg.velocity and tr.measured is not None \\\n"
        "                else measured",
        "            nxt = measured",
        ["tests/runtime/test_tracking.py"],
        "the tracker makes no constant-velocity prediction (the next box is the last pose's)",
    ),
    Mutant(
        "tracking-no-jump-check",
        "runtime/tracking.py",
        "if tr.t is not None and np.linalg.norm(t - tr.t) > cfg.max_jump * obj.diameter:",
        "if False:",
        ["tests/runtime/test_tracking.py"],
        "the tracker never rejects a pose that jumps",
    ),
    Mutant(
        "tracking-no-patience",
        "runtime/tracking.py",
        "if tr.misses > self.config.patience or tr.measured is None:",
        "if True:",
        ["tests/runtime/test_tracking.py"],
        "patience ignored: one bad pose drops the track at once instead of coasting",
    ),
    Mutant(
        "rank-check-never-raises",
        "poselectr/train.py",
        "if not (same and disjoint):",
        "if False:",
        ["tests/poselectr/test_train.py::test_rank_check_catches_unsynced_weights_and_shared_shards"],
        "_check_ranks never raises, whatever the ranks hold",
    ),
    Mutant(
        "drift-evaluator-self",
        "export/commands/export.py",
        'return -drift(cache["ref"], records(path), cache["points"])',
        'return -drift(cache["ref"], records(reference), cache["points"])',
        ["tests/export/test_accuracy_aware.py::test_drift_budget_scores_pose_drift_against_fp32"],
        "onnx_drift_evaluator compares the reference with itself (its records evaluated twice)",
    ),
    Mutant(
        "train-init-ignored",
        "poselectr/train.py",
        "        fresh = init_from_checkpoint(model, cfg, tc.init)",
        "        fresh = []",
        ["tests/poselectr/test_train.py::test_init_starts_from_a_checkpoint_with_a_fresh_schedule"],
        "--init is ignored (init_from_checkpoint is never called)",
    ),
    Mutant(
        "openvino-distill-conv-int8",
        "export/quantize.py",
        "if any(s in n for s in DEFAULT_FLOAT_SCOPES) or DISTILL_CONV.match(n)]",
        "if any(s in n for s in DEFAULT_FLOAT_SCOPES)]",
        ["tests/runtime/test_openvino_session.py::test_openvino_int8_drifts_no_more_than_onnxruntime_int8"],
        "the distilling conv is quantized again, and OpenVINO's int8 outputs drift 4.5x ORT's",
    ),
    Mutant(
        "openvino-dynamic-batch-1",
        "runtime/openvino_session.py",
        "                model.reshape(shapes)",
        "                pass",
        ["tests/runtime/test_openvino_session.py::test_a_dynamic_batch_file_runs_compiled_at_fixed_batch_sizes"],
        "a dynamic-batch file runs on dynamic-shape compiles, 0.55 ms a call slower at batch 1",
    ),
    Mutant(
        "fine-features-dropped",
        "poselectr/models/poselectr.py",
        "        return self.proj(coarse) + self.fine_proj(nn.functional.pixel_unshuffle(fine, 2))",
        "        return self.proj(coarse)",
        ["tests/poselectr/models/test_poselectr_model.py::"
         "test_fine_features_start_as_the_model_without_them_and_then_read_the_stride_8_map",
         "tests/export/test_export_onnx.py::test_a_model_with_fine_features_exports_and_matches_torch"],
        "--fine-features builds the branch but the grid never adds it",
    ),
    Mutant(
        "crop-geometry-zero-in-training",
        "poselectr/train.py",
        "            geometry = batch_crop_geometry(batch) if cfg.model.crop_geometry else None",
        "            geometry = torch.zeros(len(images), 3) if cfg.model.crop_geometry else None",
        ["tests/poselectr/test_train.py::"
         "test_crop_geometry_grows_from_zero_trains_on_the_crops_geometry_and_is_evaluated_with_it"],
        "--crop-geometry trains on a constant instead of each crop's place in the frame",
    ),
    Mutant(
        "crop-geometry-ignored-by-the-head",
        "poselectr/models/head.py",
        "            h = h + self.geometry(geometry.to(h.dtype).reshape(b, 3) * GEOMETRY_SCALE)",
        "            h = h + 0 * self.geometry(geometry.to(h.dtype).reshape(b, 3) * GEOMETRY_SCALE)",
        ["tests/poselectr/models/test_poselectr_model.py::"
         "test_crop_geometry_starts_as_the_model_without_it_and_then_reads_where_the_crop_sits"],
        "the head builds the geometry input but its output never depends on it",
    ),
    Mutant(
        "crop-geometry-zero-in-evaluation",
        "poselectr/evaluate.py",
        "                        crop_geometry(_np(b[\"K\"]), _np(b[\"box\"])))",
        "                        np.zeros((len(b[\"K\"]), 3), np.float32))",
        ["tests/poselectr/test_train.py::"
         "test_crop_geometry_grows_from_zero_trains_on_the_crops_geometry_and_is_evaluated_with_it"],
        "evaluation hands a crop-geometry model a constant instead of each crop's geometry",
    ),
    Mutant(
        "crop-geometry-zero-in-the-pipeline",
        "runtime/pipeline.py",
        "crop_geometry(K, squares) if self.metadata.crop_geometry else None",
        "np.zeros((len(squares), 3), np.float32) if self.metadata.crop_geometry else None",
        ["tests/runtime/test_runtime_pipeline.py::test_a_crop_geometry_model_is_fed_each_crops_ray_and_size"],
        "the live pipeline feeds a crop-geometry model a constant instead of each crop's geometry",
    ),
    Mutant(
        "depth-correction-ignored-by-the-runtime",
        "runtime/postprocess.py",
        "                                   metadata.rotation, depth_coefficients(metadata.objects, ids))",
        "                                   metadata.rotation, None)",
        ["tests/runtime/test_runtime_postprocess.py::test_each_object_decodes_with_its_own_depth_correction"],
        "the runtime decodes poses without the depth correction its model file carries",
    ),
    Mutant(
        "depth-correction-ignored-by-evaluation",
        "poselectr/evaluate.py",
        "                           depth_coefficients(objects, _np(b[\"obj_id\"])))",
        "                           None)",
        ["tests/export/test_depth_correction_chain.py"],
        "`eval --checkpoint` scores a fitted checkpoint without its depth correction",
    ),
    Mutant(
        "depth-correction-dropped-from-the-model-file",
        "runtime/metadata.py",
        "            if not o[\"depth_correction\"]:",
        "            if True:",
        ["tests/export/test_depth_correction_chain.py"],
        "export writes a fitted checkpoint's file without its depth correction",
    ),
    Mutant(
        "depth-fit-keeps-the-failures",
        "poselectr/depth_fit.py",
        "    keep = np.abs(e) < max_abs_log_error",
        "    keep = np.abs(e) < np.inf",
        ["tests/poselectr/test_depth_fit.py"],
        "the depth fit is steered by crops whose depth failed instead of the bias",
    ),
    Mutant(
        "gptq-without-error-feedback",
        "export/gptq.py",
        "        w[:, j + 1:] -= err[:, None]",
        "        w[:, j + 1:] -= 0 * err[:, None]",
        ["tests/export/test_gptq.py"],
        "GPTQ rounds to nearest: the weights not yet rounded no longer compensate the error",
    ),
    Mutant(
        "gptq-not-applied",
        "export/quantize.py",
        "            round_conv_weights(proto, pre_proto, feeds)",
        "            (lambda *a: 0)(proto, pre_proto, feeds)",
        ["tests/export/test_gptq.py"],
        "quantize_int8(rounding='gptq') writes the nearest-rounded file",
    ),
    Mutant(
        "int8-adds-left-to-qlinearadd",
        "export/float_ops.py",
        "        if node.op_type == \"Add\" and len(node.input) == 2",
        "        if node.op_type == \"NoSuchOp\" and len(node.input) == 2",
        ["tests/export/test_int8_adds.py"],
        "the residual adds are fused into QLinearAdd, which rounds differently on ARM and x86-64",
    ),
    Mutant(
        "int8-sequential-target-ignored",
        "export/gptq.py",
        "            weights = layer.target(damping)",
        "            weights = weights",
        ["tests/export/test_gptq.py"],
        "sequential rounding rounds the fp32 weights, not those fitted to the int8 inputs",
    ),
    Mutant(
        "int8-sequential-depthwise-transposed",
        "export/gptq.py",
        'np.einsum("ok,okm->om", w[live], c[live] - h[live])',
        'np.einsum("ok,omk->om", w[live], c[live] - h[live])',
        ["tests/export/test_gptq.py"],
        "each depthwise channel's correction is taken through the transposed cross moment",
    ),
    Mutant(
        "int8-sequential-fp32-inputs",
        "export/gptq.py",
        "                          int8_sess.run([conv.input[0]], feed)[0])",
        "                          fp32_sess.run([layer.node.input[0]], feed)[0])",
        ["tests/export/test_gptq.py"],
        "each layer is fitted to what fp32 feeds it, not what the int8 graph does",
    ),
    Mutant(
        "int8-sequential-bias-uncorrected",
        "export/gptq.py",
        "            _shift_bias(conv, layer.bias_shift(deq), inits, dq_of)",
        "            pass",
        ["tests/export/test_gptq.py"],
        "each channel keeps the mean of its output error",
    ),
    Mutant(
        "int8-boundaries-requantized",
        "export/quantize.py",
        "            boundaries_in_float(proto)",
        "            (lambda p: 0)(proto)",
        ["tests/export/test_int8_boundaries.py"],
        "the image and the Gemm outputs GELU reads are rounded to 8 bits for float ops",
    ),
    Mutant(
        "int8-boundaries-through-reshapes-ignored",
        "export/float_ops.py",
        "            if r.op_type in _DATA_MOVEMENT and r.input[0] == tensor",
        "            if False and r.input[0] == tensor",
        ["tests/export/test_int8_boundaries.py"],
        "a Gemm output an int8 product reads through a reshape loses its quantization: that product runs float",
    ),
    Mutant(
        "int8-boundaries-direct-readers-ignored",
        "export/float_ops.py",
        "            elif (r.op_type == \"QuantizeLinear\" or r.op_type in QUANTIZED_OPS",
        "            elif (r.op_type == \"QuantizeLinear\" or False",
        ["tests/export/test_int8_boundaries.py"],
        "a Gemm output that another Gemm reads directly loses its quantization: that Gemm runs float",
    ),
    Mutant(
        "int8-boundaries-any-requantized-reader",
        "export/float_ops.py",
        "                  or (r.op_type in _FUSABLE and requantized(r))):",
        "                  or requantized(r)):",
        ["tests/export/test_int8_boundaries.py"],
        "a Gemm output GELU reads is requantized because the GELU's output is: no float boundary",
    ),
    Mutant(
        "mse-ranges-not-used",
        "export/quantize.py",
        "            cache = _mse_ranges_cached(fp32_path, pre,",
        "            _ = _mse_ranges_cached(fp32_path, pre,",
        ["tests/export/test_mse_ranges.py"],
        "--calib-method mse computes its ranges but the quantizer keeps MinMax's",
    ),
    Mutant(
        "mse-error-ignores-clipping",
        "export/mse_ranges.py",
        "    q = np.clip(np.round(values / scale) + zero_point, 0, levels - 1)",
        "    q = np.round(values / scale) + zero_point",
        ["tests/export/test_mse_ranges.py"],
        "the round trip forgets the clip, so every range looks free of clipping error",
    ),
    Mutant(
        "mse-sample-ignores-the-tensors-bounds",
        "export/mse_ranges.py",
        "    lo0, hi0 = bounds if bounds is not None else",
        "    lo0, hi0 = (values.min(), values.max()) if bounds is None else",
        ["tests/export/test_mse_ranges.py"],
        "a histogram is searched within its points' bounds, not the whole tensor's",
    ),
    Mutant(
        "mse-ranges-cache-never-read",
        "export/quantize.py",
        "    if key is not None and Path(ranges_cache).exists() and key_file.exists() and key_file.read_text() == key:",
        "    if False:",
        ["tests/export/test_accuracy_aware.py::test_the_activation_ranges_are_fitted_once_for_every_trial"],
        "accuracy_aware fits the same activation ranges again on every trial",
    ),
    Mutant(
        "quant-variants-ignore-the-base-ranges",
        "benchmarks/quant_variants.py",
        '            v["kwargs"] = {"method": method, **v["kwargs"]}',
        '            v["kwargs"] = {"method": "mse", **v["kwargs"]}',
        ["tests/benchmarks/test_quant_variants.py"],
        "every variant of the LM-O file is built with MSE ranges, so none changes one thing from it",
    ),
    Mutant(
        "mse-ranges-cache-ignores-its-key",
        "export/quantize.py",
        "    if key is not None and Path(ranges_cache).exists() and key_file.exists() and key_file.read_text() == key:",
        "    if key is not None and Path(ranges_cache).exists():",
        ["tests/export/test_accuracy_aware.py::test_a_ranges_cache_of_other_crops_is_fitted_again"],
        "a ranges cache written for other calibration crops (or another model) is reused as it is",
    ),
    Mutant(
        "mse-histogram-takes-nan",
        "export/mse_ranges.py",
        "        if not np.isfinite(flat).all():\n            raise PoselectrError(_non_finite(self.name))\n",
        "",
        ["tests/export/test_mse_ranges.py"],
        "a NaN in a calibration tensor lands in bin 0 and every range's error reads NaN: 5% kept",
    ),
    Mutant(
        "mse-histogram-counts-ignored",
        "export/mse_ranges.py",
        "        ranges[name] = mse_range(points, bounds[name], weights=counts)",
        "        ranges[name] = mse_range(points, bounds[name])",
        ["tests/export/test_mse_ranges.py"],
        "every occupied histogram bin weighs the same, so a sparse tail keeps its whole range",
    ),
    Mutant(
        "box-fit-ignores-occlusion",
        "runtime/box_fit.py",
        "    keep = np.abs(edges - ext) < tol",
        "    keep = np.ones(4, bool)",
        ["tests/runtime/test_box_fit.py"],
        "an occluded side of the box is fitted as the object's own: occluded objects pushed away",
    ),
    Mutant(
        "box-fit-takes-loose-boxes",
        "runtime/box_fit.py",
        "    keep = np.abs(edges - ext) < tol",
        "    keep = edges - ext < tol\n    keep[[1, 3]] = ext[[1, 3]] - edges[[1, 3]] < tol[[1, 3]]",
        ["tests/runtime/test_box_fit.py"],
        "a loose, hand-drawn box is fitted as tight: the object pulled towards the camera",
    ),
    Mutant(
        "box-fit-refines-tracked-boxes",
        "runtime/postprocess.py",
        "d.box is not None and not d.tracked for d in detections",
        "d.box is not None for d in detections",
        ["tests/runtime/test_box_fit.py"],
        "the tracker's own box, made from the last pose, is taken as a measurement of this frame",
    ),
    Mutant(
        "box-fit-bias-not-divided-out",
        "runtime/box_fit.py",
        "weight * fit * np.exp(-log_bias)",
        "weight * fit",
        ["tests/runtime/test_box_fit.py"],
        "the rasterised box's scale bias is left in the refined depth",
    ),
    Mutant(
        "box-fit-one-tolerance-for-both-axes",
        "runtime/box_fit.py",
        "    tol = a * np.array([box[2], box[2], box[3], box[3]], np.float64)",
        "    tol = a * max(float(box[2]), float(box[3]))",
        ["tests/runtime/test_box_fit.py"],
        "a long thin box's short sides pass with the height half wrong and set the depth alone",
    ),
    Mutant(
        "tta-last-crop-taken-for-nominal",
        "runtime/postprocess.py",
        "    nominal = np.arange(B) * n\n",
        "    nominal = np.arange(B) * n + (n - 1)\n",
        ["tests/runtime/test_test_time_crops.py"],
        "the box refinement and the paint check read a shifted crop as the one the box was cut for",
    ),
    Mutant(
        "tta-whole-frame-crops-repeated",
        "runtime/pipeline.py",
        "                batch = np.tile(batch, (len(dets), 1, 1, 1))",
        "                batch = np.repeat(batch, len(dets), axis=0)",
        ["tests/runtime/test_test_time_crops.py"],
        "several whole-frame detections get one another's shifted crops",
    ),
    Mutant(
        "tta-refined-per-crop",
        "runtime/postprocess.py",
        "    if n > 1:\n        R, t = combine_poses(R, t, n)\n",
        "    if n > 1:\n        t = refine_batch(R, t, np.repeat([d.obj_id for d in detections], n), K, "
        "np.repeat([d.box for d in detections], n, axis=0), metadata.objects, frame_size)[0]\n"
        "        R, t = combine_poses(R, t, n)\n",
        ["tests/runtime/test_test_time_crops.py"],
        "each crop's pose is box-refined before the average, and the average refined again",
    ),
    Mutant(
        "tta-arithmetic-mean-depth",
        "runtime/test_time_crops.py",
        "        z = np.exp(np.log(ts[:, 2]).mean())",
        "        z = ts[:, 2].mean()",
        ["tests/runtime/test_test_time_crops.py"],
        "one crop's far outlier pulls the averaged depth further than a near one",
    ),
    Mutant(
        "tta-crops-behind-the-camera-averaged-in",
        "runtime/test_time_crops.py",
        "        ok &= t[..., 2] > 0",
        "        ok &= t[..., 2] != 0",
        ["tests/runtime/test_test_time_crops.py"],
        "a crop decoded behind the camera is averaged into the pose",
    ),
    Mutant(
        "tta-eval-crops-not-the-runtimes",
        "poselectr/data/dataset.py",
        "            boxes = shifted_squares(box[None], self.test_time_crops)[1:]",
        "            boxes = shifted_squares(box[None], self.test_time_crops)[1:] * 1.01",
        ["tests/poselectr/data/test_pose_dataset.py"],
        "eval scores other crops than the runtime feeds the network",
    ),
    Mutant(
        "tta-turned-poses-not-turned-back",
        "runtime/postprocess.py",
        "        R, t = combine_poses(*unturn(R, t, K, squares, n), n)",
        "        R, t = combine_poses(R, t, n)",
        ["tests/runtime/test_test_time_crops.py"],
        "the poses of turned crops are averaged as they were read, in the rolled camera",
    ),
    Mutant(
        "tta-eval-turned-poses-not-turned-back",
        "poselectr/evaluate.py",
        "            R, t = combine_poses(*unturn(R, t, K, box, n), n)",
        "            R, t = combine_poses(R, t, n)",
        ["tests/poselectr/test_evaluate.py"],
        "eval averages the turned crops' poses unturned: it scores another pose than run gives",
    ),
    Mutant(
        "tta-turned-back-the-wrong-way",
        "runtime/test_time_crops.py",
        "                                            angles[turned]), 1, 2)",
        "                                            -angles[turned]), 1, 2)",
        ["tests/runtime/test_test_time_crops.py"],
        "crops turned one way, their poses turned back the other (as if the roll's sign were a guess)",
    ),
    Mutant(
        "tta-turned-crop-border-not-masked",
        "runtime/preprocess.py",
        "            out[~_inside_frame(A, size, w, h)] = 0",
        "            pass",
        ["tests/runtime/test_runtime_preprocess.py"],
        "a turned undistorted crop past the frame shows what the lens polynomial folds back",
    ),
    Mutant(
        "tta-turn-about-the-wrong-centre",
        "runtime/geometry.py",
        "    return np.hstack([A, (0.5 * out_size - A @ np.array([cx, cy]))[:, None]])",
        "    return np.hstack([A, (0.5 * out_size - A @ np.array([cx, cy]) + 1.0)[:, None]])",
        ["tests/runtime/test_test_time_crops.py"],
        "the crop turns about a point a pixel off its centre",
    ),
    Mutant(
        "tta-turns-for-any-model",
        "runtime/test_time_crops.py",
        "    if lo is not None and lo <= -180.0 + ROLL_SLACK and hi >= 180.0 - ROLL_SLACK:",
        "    if True:",
        ["tests/runtime/test_test_time_crops.py"],
        "turned crops fed to a model trained on upright views (LM-O: 48.8 -> 14.2%)",
    ),
    Mutant(
        "camera-roll-not-recorded",
        "poselectr/train.py",
        '    keep = ("config", "model", "epoch", "history", "best_metric", "objects", "camera_roll")',
        '    keep = ("config", "model", "epoch", "history", "best_metric", "objects")',
        ["tests/poselectr/test_train.py::test_train_writes_checkpoints_log_and_curves"],
        "best.pt forgets the views it was trained on, so its exports refuse turned crops",
    ),
    Mutant(
        "box-fit-single-solve",
        "runtime/box_fit.py",
        "ITERATIONS = 4 ",
        "ITERATIONS = 1 ",
        ["tests/runtime/test_box_fit.py"],
        "never re-linearised: a start off to the side fits the wrong extreme points",
    ),
    Mutant(
        "paint-check-no-margin",
        "runtime/paint_check.py",
        "    if scores[1 + k] > scores[0] + margin:",
        "    if scores[1 + k] > scores[0] - margin:",
        ["tests/runtime/test_paint_check.py"],
        "a spin that paints the crop no better than the network's rotation replaces it",
    ),
    Mutant(
        "paint-check-sees-through-the-object",
        "runtime/paint_check.py",
        "    return ok & (z <= nearest[flat] + depth_tolerance)",
        "    return ok",
        ["tests/runtime/test_paint_check.py"],
        "the far side's paint, hidden behind the near side, is compared with the crop's pixels",
    ),
    Mutant(
        "paint-check-light-sensitive",
        "runtime/paint_check.py",
        '    cov = np.einsum("mnc,nc->mc", observed, colours) - sum_o * sum_e / n',
        '    cov = np.einsum("mnc,nc->mc", observed, colours)',
        ["tests/runtime/test_paint_check.py"],
        "the scene's brightness and colour cast enter the paint comparison",
    ),
    Mutant(
        "paint-check-faces-in-the-model-frame",
        "runtime/paint_check.py",
        "(np.swapaxes(R, 1, 2) @ t) @ normals.T",
        "(R @ t) @ normals.T",
        ["tests/runtime/test_paint_check.py"],
        "which side faces the camera is decided with R t, not R^T t: the hidden side is compared",
    ),
    Mutant(
        "paint-check-crop-camera-unscaled",
        "runtime/paint_check.py",
        "    return np.vstack([crop_matrix(square, size), [0.0, 0.0, 1.0]]) @ np.asarray(K, dtype=np.float64)",
        "    return np.asarray(K, dtype=np.float64)",
        ["tests/runtime/test_paint_check.py"],
        "the paint is projected with the frame's camera into the crop: every point lands elsewhere",
    ),
    Mutant(
        "paint-check-ignores-bgr",
        "runtime/postprocess.py",
        '            rgb = crops[:, ::-1] if metadata.colour.upper() == "BGR" else crops  # the paint is RGB',
        "            rgb = crops",
        ["tests/runtime/test_paint_check.py"],
        "a BGR model's crops are compared with RGB paint: red read as blue",
    ),
    Mutant(
        "paint-check-pooled-channels",
        "runtime/paint_check.py",
        "    return np.where(count >= MIN_POINTS, r.mean(axis=1), -1.0)",
        "    r = cov.sum(axis=1) / np.sqrt(np.maximum(var_o.sum(axis=1), 0.0)\n"
        "                                  * np.maximum(var_e.sum(axis=1), 0.0) + 1e-12)\n"
        "    return np.where(count >= MIN_POINTS, r, -1.0)",
        ["tests/runtime/test_paint_check.py"],
        "the channels pooled: a camera's white balance reweights them and moves the choice",
    ),
    Mutant(
        "paint-check-takes-grazing-points",
        "runtime/paint_check.py",
        "FACING_COS = 0.4",
        "FACING_COS = 0.0",
        ["tests/runtime/test_paint_check.py"],
        "points seen edge-on, whose pixels mix paint and background, are compared",
    ),
    Mutant(
        "paint-check-kept-where-it-loses-on-odd-ids",
        "poselectr/paint_fit.py",
        "        if halves[0] >= MIN_GAIN and halves[1] >= 0.0:",
        "        if halves[0] >= MIN_GAIN:",
        ["tests/poselectr/test_paint_fit.py"],
        "an object whose check gains on one half of the validation root only keeps it",
    ),
    Mutant(
        "mse-histogram-keeps-the-last-batch",
        "export/mse_ranges.py",
        "        self.counts += np.bincount(index, minlength=self.bins)",
        "        self.counts = np.bincount(index, minlength=self.bins).astype(float)",
        ["tests/export/test_mse_ranges.py"],
        "each calibration batch replaces the counts of the batches before it",
    ),
    Mutant(
        "gptq-uses-the-dtype-range",
        "export/gptq.py",
        "    lo, hi = np.maximum(zp - reach, info.min), np.minimum(zp + reach, info.max)",
        "    lo, hi = np.full(out, float(info.min)), np.full(out, float(info.max))",
        ["tests/export/test_gptq.py"],
        "GPTQ writes integers outside the quantizer's range: 7-bit weights leave 7 bits",
    ),
    Mutant(
        "gptq-depthwise-shares-one-hessian",
        "export/gptq.py",
        "    h = np.broadcast_to(h, (out, k, k)).copy() if h.ndim == 3 else h[None].copy()",
        "    h = np.broadcast_to(h[:1], (out, k, k)).copy() if h.ndim == 3 else h[None].copy()",
        ["tests/export/test_gptq.py"],
        "every depthwise channel is rounded with the first channel's input statistics",
    ),
    Mutant(
        "eval-misses-ignored",
        "poselectr/evaluate.py",
        "missed = np.full(misses.get(obj_id, 0), np.inf)",
        "missed = np.full(0, np.inf)",
        ["tests/poselectr/test_evaluate.py::test_instances_without_an_estimate_count_as_failures"],
        "instances without a detection are silently dropped instead of counted as failures",
    ),
    Mutant(
        "synth-position-ids",
        "poselectr/synth/generate.py",
        "gts.append(bop_writer.gt_entry(p.R, p.t, self.obj_ids[p.mesh]))",
        "gts.append(bop_writer.gt_entry(p.R, p.t, p.mesh + 1))",
        ["tests/poselectr/synth/test_synth_bop_models.py::test_bop_models_keep_their_ids_and_symmetries_through_synth"],
        "renders of a BOP models folder are labelled 1..N instead of the BOP ids",
    ),
    Mutant(
        "coords-transposed-pose",
        "poselectr/data/coordinates.py",
        "@ np.asarray(R, dtype=np.float64)  # R^T (X - t)",
        "@ np.asarray(R, dtype=np.float64).T",
        ["tests/poselectr/data/test_coordinates.py"],
        "coordinate targets use R instead of R^T: camera points mapped into the wrong model frame",
    ),
    Mutant(
        "coord-loss-no-symmetry",
        "poselectr/losses.py",
        "coord = per_sym.min(dim=1).values.mean()",
        "coord = per_sym[:, 0].mean()",
        ["tests/poselectr/test_losses.py::test_coordinate_loss_forgives_only_the_symmetry"],
        "the coordinate loss charges a symmetric object's equivalent points",
    ),
    Mutant(
        "coord-head-shipped",
        "poselectr/train.py",
        'out["model"] = without_coordinate_head(out["model"])  # training-only',
        "pass",
        ["tests/poselectr/data/test_online.py::test_coordinate_head_trains_online_and_stays_out_of_the_deployed_model"],
        "best.pt keeps the training-only coordinate head's weights",
    ),
    Mutant(
        "tracking-appearance-ignored",
        "runtime/tracking.py",
        "        if d > cfg.max_appearance:",
        "        if False:",
        ["tests/runtime/test_tracking.py"],
        "the appearance check never rejects: a track that slid onto another object follows it",
    ),
    Mutant(
        "tracking-outline-ignored",
        "runtime/tracking.py",
        "                         for o in self.objects.values() if o.outline}",
        "                         for o in self.objects.values() if False}",
        ["tests/runtime/test_tracking.py"],
        "boxes centre on the 3D box's centre again: a cone seen from above is cropped 17% off",
    ),
    Mutant(
        "outline-not-the-hull",
        "poselectr/data/outline.py",
        "        hull = v[np.unique(ConvexHull(v).simplices)]",
        "        hull = v[: max(len(v) // 2, 1)]",
        ["tests/poselectr/data/test_outline.py"],
        "the outline is any vertices, not the hull's: its projected box misses the silhouette's",
    ),
    Mutant(
        "pm-chordal-ignores-symmetry",
        "poselectr/losses.py",
        "            diff = (R_hat - R_sym[rows, best]).pow(2).sum((1, 2))",
        "            diff = (R_hat - R_net).pow(2).sum((1, 2))",
        ["tests/poselectr/test_losses.py"],
        "the chordal term charges a symmetric object's equivalent poses",
    ),
    Mutant(
        "tracking-appearance-grey-by-hue",
        "runtime/appearance.py",
        "    coloured = sat >= MIN_SATURATION",
        "    coloured = sat >= 0",
        ["tests/runtime/test_tracking.py"],
        "grey pixels are binned by their (meaningless) hue: a silver object swapped for a dark one looks the same",
    ),
]


def repo_root() -> Path:
    here = Path(__file__).resolve().parent
    out = subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=here, check=True,
                         capture_output=True, text=True)
    return Path(out.stdout.strip())


def repo_files(root: Path) -> list[str]:
    """Tracked files plus untracked files git does not ignore (paths relative to `root`)."""
    names: set[str] = set()
    for extra in ([], ["--others", "--exclude-standard"]):
        out = subprocess.run(["git", "ls-files", "-z", *extra], cwd=root, check=True,
                             capture_output=True)
        names.update(n for n in out.stdout.decode("utf-8", "surrogateescape").split("\0") if n)
    return sorted(names)


def copy_repo(root: Path, dest: Path) -> int:
    """Copy the repository's files into `dest`; returns how many were copied."""
    count = 0
    for name in repo_files(root):
        src = root / name
        if not src.exists() and not src.is_symlink():
            continue  # tracked but deleted in the working tree
        if src.is_dir() and not src.is_symlink():
            continue  # a submodule: not needed by the tests
        target = dest / name
        target.parent.mkdir(parents=True, exist_ok=True)
        if src.is_symlink():
            target.symlink_to(os.readlink(src))
        else:
            shutil.copy2(src, target)
        count += 1
    return count


def read_text(path: Path) -> str:
    with path.open(encoding="utf-8", newline="") as f:
        return f.read()


def write_text(path: Path, text: str) -> None:
    with path.open("w", encoding="utf-8", newline="") as f:
        f.write(text)


def stale_reason(m: Mutant, tree: Path) -> str | None:
    """Why `m` no longer fits the code or the tests in `tree`, or None when it does."""
    path = tree / m.path
    if not path.is_file():
        return f"{m.path} does not exist"
    if m.old == m.new:
        return "old and new are the same"
    n = read_text(path).count(m.old)
    if n != 1:
        return f"`old` occurs {n} times in {m.path}, not once"
    if not m.tests:
        return "no tests named"
    for test in m.tests:
        file, _, node = test.partition("::")
        if not (tree / file).is_file():
            return f"test file {file} does not exist"
        func = node.split("::")[-1].split("[")[0]
        if func and f"def {func}(" not in read_text(tree / file):
            return f"{file} has no test {func}"
    return None


def pytest_env(tree: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(tree), os.environ.get("PYTHONPATH", "")) if p)
    # No .pyc files: a restored file must never be shadowed by its mutant's bytecode.
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return env


def check_imports_resolve(tree: Path) -> str | None:
    """The packages must import from the copy, not from the editable install (None: they do)."""
    code = ("import importlib.util, sys\n"
            f"for name in {PACKAGES!r}:\n"
            "    spec = importlib.util.find_spec(name)\n"
            "    print(name, spec.origin if spec else None)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=tree, env=pytest_env(tree),
                         capture_output=True, text=True, timeout=120)
    tree_s = str(tree.resolve())
    for line in out.stdout.splitlines():
        name, _, origin = line.partition(" ")
        if not origin or origin == "None" or not str(Path(origin).resolve()).startswith(tree_s):
            return f"{name} resolves to {origin}, not to the copy in {tree}"
    return None if out.returncode == 0 else out.stderr.strip()


def run_pytest(tree: Path, tests: list[str], timeout_s: int = TIMEOUT_S) -> tuple[int | None, str]:
    """pytest's exit status (None: timed out) and its combined output."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests]
    proc = subprocess.Popen(cmd, cwd=tree, env=pytest_env(tree), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=timeout_s)
        return proc.returncode, out
    except subprocess.TimeoutExpired:
        _kill_group(proc)
        out, _ = proc.communicate()
        return None, out
    except BaseException:  # Ctrl-C: pytest runs in its own session and would not see it
        _kill_group(proc)
        proc.communicate()
        raise


def _kill_group(proc: subprocess.Popen) -> None:
    """Kill pytest and whatever it started (torchrun ranks, dataloader workers)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def first_failure(output: str) -> str:
    """The first FAILED/ERROR node of pytest's short summary (-ra), without its message."""
    for line in output.splitlines():
        if line.startswith(("FAILED ", "ERROR ")):
            return line.split(" - ", 1)[0]
    return ""


def tail(output: str, lines: int = 25) -> str:
    return "\n".join(output.rstrip().splitlines()[-lines:])


def run_mutant(m: Mutant, tree: Path) -> Outcome:
    start = time.perf_counter()
    reason = stale_reason(m, tree)
    if reason is not None:
        return Outcome(m, "stale", 0.0, f"stale mutant: {reason}")
    path = tree / m.path
    original = read_text(path)
    try:
        write_text(path, original.replace(m.old, m.new, 1))
        rc, output = run_pytest(tree, m.tests)
    finally:
        write_text(path, original)
    seconds = time.perf_counter() - start
    if rc == 1:
        return Outcome(m, "killed", seconds, first_failure(output) or "tests failed")
    if rc == 0:
        return Outcome(m, "SURVIVED", seconds, "the tests passed with the bug in")
    what = f"timed out after {TIMEOUT_S} s" if rc is None else f"pytest exit status {rc}"
    if rc == 5:
        what += " (no tests collected)"
    elif rc == 2:
        what += " (interrupted: a collection or import error?)"
    print(tail(output), file=sys.stderr)
    return Outcome(m, "error", seconds, what)


def markdown_table(outcomes: list[Outcome]) -> str:
    lines = ["| mutant | file | result | s | detail |", "|---|---|---|---:|---|"]
    for o in outcomes:
        detail = o.detail.replace("|", "\\|")
        lines.append(f"| {o.mutant.name} | {o.mutant.path} | {o.status} | {o.seconds:.0f} | {detail} |")
    return "\n".join(lines)


def select(names: str | None) -> list[Mutant]:
    if not names:
        return list(MUTANTS)
    wanted = [n.strip() for n in names.split(",") if n.strip()]
    known = {m.name for m in MUTANTS}
    unknown = [n for n in wanted if n not in known]
    if unknown:
        raise SystemExit(f"unknown mutant(s): {', '.join(unknown)} (see --list)")
    return [m for m in MUTANTS if m.name in wanted]


def print_list(mutants: list[Mutant]) -> None:
    for m in mutants:
        print(f"{m.name}\n    {m.path}: {m.why}\n    tests: {' '.join(m.tests)}")


def baseline(tree: Path, mutants: list[Mutant]) -> bool:
    """Run every selected mutant's tests on the unmutated copy; True when they pass."""
    tests = list(dict.fromkeys(t for m in mutants for t in m.tests))
    print(f"baseline: {len(tests)} test targets, unmutated ...", flush=True)
    start = time.perf_counter()
    rc, output = run_pytest(tree, tests, timeout_s=4 * TIMEOUT_S)
    print(f"baseline: pytest exit status {rc} in {time.perf_counter() - start:.0f} s", flush=True)
    if rc != 0:
        print(tail(output), file=sys.stderr)
    return rc == 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", metavar="NAME,...", help="run just these mutants")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--baseline", action="store_true",
                        help="first run the selected mutants' tests unmutated (they must pass)")
    args = parser.parse_args(argv)
    mutants = select(args.only)
    if args.list:
        print_list(mutants)
        return 0

    root = repo_root()
    with tempfile.TemporaryDirectory(prefix="poselectr-mutations-") as tmp:
        tree = Path(tmp)
        n = copy_repo(root, tree)
        print(f"copied {n} files of {root} to {tree}", flush=True)
        problem = check_imports_resolve(tree)
        if problem is not None:
            print(f"cannot run: {problem}", file=sys.stderr)
            return 1
        if args.baseline and not baseline(tree, mutants):
            print("the tests fail without any mutant; fix them first", file=sys.stderr)
            return 1
        outcomes: list[Outcome] = []
        for m in mutants:
            o = run_mutant(m, tree)
            outcomes.append(o)
            extra = f"  ({o.detail})" if o.detail else ""
            print(f"{m.name:<38} {o.status:<8} {o.seconds:6.1f} s{extra}", flush=True)

    print()
    print(markdown_table(outcomes))
    counts = {s: sum(o.status == s for o in outcomes) for s in ("killed", "SURVIVED", "stale", "error")}
    print()
    print(", ".join(f"{v} {k}" for k, v in counts.items()) + f" of {len(outcomes)} mutants")
    return 0 if counts["killed"] == len(outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
