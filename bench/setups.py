"""Inside a measurement process: set one thing up, then time it on request.

`SETUPS` maps a spec's "setup" (see `bench.workers.Worker`) to a function of the spec that
returns (fn, info, extra): `fn()` is one timed call; `info` goes to the parent with "ready"
(RSS after importing the backend's library, load time, versions, ...); `extra` is None or
(final, warm): final() -> dict sent at exit, warm() for the untimed calls. Each setup imports
only what its one backend needs.
"""

from __future__ import annotations

import time
from pathlib import Path

from bench.backends import ov_config


def _status_mb(key: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _inputs(batch: int, size: int):
    """(images, obj_index, geometry): random crops of object 0, cut at a plausible off-axis box
    (the geometry input only models trained with --crop-geometry read)."""
    import numpy as np

    x = np.random.default_rng(0).standard_normal((batch, 3, size, size)).astype(np.float32)
    geometry = np.tile(np.array([[0.15, -0.1, 0.25]], np.float32), (batch, 1))
    return x, np.zeros(batch, np.int64), geometry


def _openvino_feed(model, x, idx, geometry) -> dict:
    """The OpenVINO feed of the inputs `model` has (the geometry only where the graph takes it)."""
    from runtime.metadata import INPUT_GEOMETRY, INPUT_IMAGE, INPUT_OBJECT

    names = {n for i in model.inputs for n in i.get_names()}
    feed = {INPUT_IMAGE: x, INPUT_OBJECT: idx}
    if INPUT_GEOMETRY in names:
        feed[INPUT_GEOMETRY] = geometry
    return feed


def _setup_torch(spec: dict):
    import torch

    info = {"rss_after_import_mb": _status_mb("VmRSS"), "versions": {"torch": torch.__version__}}
    torch.set_num_threads(spec["threads"])
    t0 = time.perf_counter()
    if spec.get("checkpoint"):
        from poselectr.checkpoint import model_from_checkpoint

        model = model_from_checkpoint(spec["checkpoint"])[0]
    else:
        from poselectr.config import ModelConfig
        from poselectr.models import build_model

        torch.manual_seed(0)
        model = build_model(ModelConfig(**spec["model_config"])).eval()
    info["load_s"] = time.perf_counter() - t0
    x, idx, geo = _inputs(spec["batch"], spec["input_size"])
    xt, it, gt = torch.from_numpy(x), torch.from_numpy(idx), torch.from_numpy(geo)

    def fn():
        with torch.inference_mode():
            model(xt, it, gt)

    return fn, info, None


def _ort_session(path: str, threads: int, options: dict | None):
    """The runtime's PoseSession, or (with `options`) a raw session from the runtime's session
    options plus ``options["config"]`` entries; returns (run(images, idx, geometry), info)."""
    import onnxruntime as ort

    from runtime.session import PoseSession

    if not options:
        sess = PoseSession(path, threads=threads)
        return sess.infer, {"precision": sess.metadata.precision}
    so = PoseSession._options(threads, options.get("optimization", "all"), options.get("spinning", False))
    for k, v in (options.get("config") or {}).items():
        so.add_session_config_entry(k, str(v))
    from runtime.metadata import INPUT_GEOMETRY, INPUT_IMAGE, INPUT_OBJECT

    sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    takes_geometry = INPUT_GEOMETRY in [i.name for i in sess.get_inputs()]

    def run(images, idx, geometry):
        feed = {INPUT_IMAGE: images, INPUT_OBJECT: idx}
        if takes_geometry:
            feed[INPUT_GEOMETRY] = geometry
        return sess.run(None, feed)

    return run, {}


def _setup_ort(spec: dict):
    import onnxruntime as ort

    info = {"rss_after_import_mb": _status_mb("VmRSS"), "versions": {"onnxruntime": ort.__version__}}
    t0 = time.perf_counter()
    infer, extra = _ort_session(spec["path"], spec["threads"], spec.get("options"))
    info.update(extra, load_s=time.perf_counter() - t0)
    x, idx, geo = _inputs(spec["batch"], spec["input_size"])
    return (lambda: infer(x, idx, geo)), info, None


def _setup_openvino(spec: dict):
    import openvino as ov

    from runtime.metadata import INPUT_GEOMETRY, INPUT_IMAGE, INPUT_OBJECT

    info = {"rss_after_import_mb": _status_mb("VmRSS"), "versions": {"openvino": ov.get_version()}}
    B, S = spec["batch"], spec["input_size"]
    t0 = time.perf_counter()
    core = ov.Core()
    model = core.read_model(spec["path"])
    x, idx, geo = _inputs(B, S)
    feed = _openvino_feed(model, x, idx, geo)
    model.reshape({INPUT_IMAGE: [B, 3, S, S], INPUT_OBJECT: [B], INPUT_GEOMETRY: [B, 3]} if INPUT_GEOMETRY in feed
                  else {INPUT_IMAGE: [B, 3, S, S], INPUT_OBJECT: [B]})
    compiled = core.compile_model(model, "CPU", ov_config(spec["threads"], spec.get("precision", "f32")))
    req = compiled.create_infer_request()
    info["load_s"] = time.perf_counter() - t0
    info["precision"] = str(compiled.get_property("INFERENCE_PRECISION_HINT"))
    return (lambda: req.infer(feed)), info, None


def _setup_pipeline(spec: dict):
    """The runtime pipeline on synthetic 640x480 frames, one box, on `spec["runtime"]`
    (onnxruntime, the default, or openvino), optionally undistorting, and optionally with the pose
    tracker in the loop (`spec["track"]`: each frame's box comes from the last pose, as
    `poselectr run --track` does; on these noise frames a track may be dropped and restarted from
    the box, which costs the same work)."""
    import cv2
    import numpy as np

    from runtime.intrinsics import CameraIntrinsics
    from runtime.pipeline import STAGES, PosePipeline
    from runtime.session import open_session
    from runtime.tracking import PoseTracker

    info = {"rss_after_import_mb": _status_mb("VmRSS")}
    sess = open_session(spec["path"], spec.get("runtime", "onnxruntime"), threads=spec["threads"],
                        precision=spec.get("precision", "fp32"))
    info["session"] = type(sess).__name__
    W, H = 640, 480
    K = np.array([[600.0, 0, W / 2], [0, 600.0, H / 2], [0, 0, 1]])
    cam = CameraIntrinsics(K, np.array([-0.12, 0.05, 0.001, -0.001, 0.0]), W, H)
    pipe = PosePipeline(sess, intrinsics=cam, undistort=spec["undistort"])
    rng = np.random.default_rng(0)
    frames = [cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), (0, 0), 3.0)
              for _ in range(8)]
    boxes = [(sess.metadata.objects[0].obj_id, (240.0, 160.0, 160.0, 150.0))]
    tracker = PoseTracker(sess.metadata.objects) if spec.get("track") else None
    info["frame"] = (f"{W}x{H} BGR uint8, one 160x150 box, {'undistorted' if spec['undistort'] else 'rectified'}"
                     + (", tracked" if tracker else ""))
    state = {"i": 0, "timed": []}

    def warm():
        frame = frames[state["i"] % len(frames)]
        if tracker is None:
            pipe.process(frame, boxes)
        else:
            poses = pipe.process(frame, tracker.boxes(boxes))
            tracker.update(poses, pipe.last_K, W, H)
        state["i"] += 1

    def fn():
        warm()
        state["timed"].append(pipe.last_timings)

    def final():
        t = state["timed"]
        return {"stage_ms": {s: sum(getattr(x, s) for x in t) / max(len(t), 1) for s in STAGES}}

    return fn, info, (final, warm)


def _setup_gemm(spec: dict):
    """ORT's int8 GEMM (MatMulInteger u8 x s8 -> s32) on an n^3 product."""
    import numpy as np
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    n = spec["size"]
    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.integers(-100, 100, (n, n)).astype(np.int8), "B")
    graph = helper.make_graph(
        [helper.make_node("MatMulInteger", ["A", "B"], ["Y"])], "gemm",
        [helper.make_tensor_value_info("A", TensorProto.UINT8, [n, n])],
        [helper.make_tensor_value_info("Y", TensorProto.INT32, [n, n])], [w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    so = ort.SessionOptions()
    so.intra_op_num_threads = spec["threads"]
    sess = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    a = rng.integers(0, 255, (n, n)).astype(np.uint8)
    return (lambda: sess.run(None, {"A": a})), {}, None


def _setup_block_ort(spec: dict):
    import numpy as np
    import onnxruntime as ort

    from runtime.session import PoseSession

    x = np.random.default_rng(0).standard_normal((1, spec["nodes"], spec["dim"])).astype(np.float32)
    so = PoseSession._options(spec["threads"], "all", False)  # the runtime's session options
    sess = ort.InferenceSession(spec["path"], so, providers=["CPUExecutionProvider"])
    return (lambda: sess.run(None, {"x": x})), {}, None


def _setup_block_torch(spec: dict):
    import numpy as np
    import torch

    from poselectr.layers import PolynomialGraphConv

    torch.set_num_threads(spec["threads"])
    side = int(round(spec["nodes"] ** 0.5))
    torch.manual_seed(0)
    block = torch.nn.Sequential(*[
        PolynomialGraphConv(dim=spec["dim"], grid=(side, side), order=spec["order"], basis=spec["basis"])
        for _ in range(spec["layers"])]).eval()
    x = torch.from_numpy(np.random.default_rng(0).standard_normal((1, spec["nodes"], spec["dim"]))
                         .astype(np.float32))

    def fn():
        with torch.inference_mode():
            block(x)

    return fn, {}, None


SETUPS = {"torch": _setup_torch, "ort": _setup_ort, "openvino": _setup_openvino,
          "pipeline": _setup_pipeline, "gemm": _setup_gemm, "block-ort": _setup_block_ort,
          "block-torch": _setup_block_torch}
