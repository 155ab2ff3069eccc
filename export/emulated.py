"""Run the deployed model on another CPU architecture, emulated (qemu user mode), from the host.

The cross-platform parity check: the host cuts the crops once, the emulated interpreter runs
the torch-free `runtime.batch_infer` on exactly those numbers with that architecture's
onnxruntime kernels, and the host scores both sets of outputs. Only the kernels differ, so any
drift is the target's arithmetic (int8 kernels differ between x86-64 VNNI and ARM NEON/dotprod).

Emulation is slow (about 0.35 s per int8 crop of the edge model under qemu on this workplace's
x86-64 CPU) and its timings say nothing about the device: never report them as device timings.
This module imports neither torch nor poselectr.
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from runtime.errors import PoselectrError

TARGETS = ("aarch64",)
ENV_SCRIPT = "scripts/aarch64_env.sh"


def checkout_root() -> Path:
    """The folder holding the `runtime` package (what the emulated interpreter imports)."""
    import runtime

    return Path(runtime.__file__).resolve().parents[1]


def emulated_python(target: str = "aarch64") -> Path:
    """The emulated interpreter for `target`, built and cached by scripts/aarch64_env.sh."""
    if target not in TARGETS:
        raise PoselectrError(f"unknown target {target!r}; choose one of {', '.join(TARGETS)}")
    script = checkout_root() / ENV_SCRIPT
    if not script.is_file():
        raise PoselectrError(f"the {target} check needs {ENV_SCRIPT} from a poselectr checkout "
                             f"(not found beside {checkout_root() / 'runtime'})")
    res = subprocess.run(["bash", str(script)], capture_output=True, text=True)
    if res.returncode != 0:
        raise PoselectrError(f"{ENV_SCRIPT} could not build the {target} interpreter:\n"
                             + res.stderr.strip()[-2000:])
    return Path(res.stdout.strip().splitlines()[-1])


def emulated_outputs(model: Path, images: np.ndarray, obj_index: np.ndarray, target: str = "aarch64",
                     threads: int = 1, timeout_s: float = 3600.0,
                     geometry: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """(outputs (N, 12) float32, facts) of `model` on the crops under the emulated `target`.

    Args:
        model: an exported .onnx file.
        images: (N, 3, S, S) float32 preprocessed crops; obj_index: (N,) int64.
        geometry: (N, 3) float32 crop geometry, for a model that reads it.
        target: the architecture to emulate.
        threads: intra-op threads of the emulated session.
        timeout_s: wall-clock limit of the emulated run [s].

    Returns:
        The outputs, and {"machine", "onnxruntime", "n", "seconds"} as the emulated side saw them
        ("seconds" is emulated time, not a device timing).
    """
    python = emulated_python(target)
    root = checkout_root()
    with tempfile.TemporaryDirectory(prefix="poselectr-emu-") as tmp:
        inputs, out = Path(tmp) / "inputs.npz", Path(tmp) / "outputs.npz"
        arrays = {"images": np.ascontiguousarray(images, dtype=np.float32),
                  "obj_index": np.asarray(obj_index, dtype=np.int64)}
        if geometry is not None:
            arrays["geometry"] = np.asarray(geometry, dtype=np.float32)
        np.savez(inputs, **arrays)
        env = {**os.environ, "POSELECTR_CHECKOUT": str(root)}
        cmd = [str(python), "-m", "runtime.batch_infer", "--model", str(Path(model).resolve()),
               "--inputs", str(inputs), "--out", str(out), "--threads", str(threads)]
        try:
            res = subprocess.run(cmd, capture_output=True, text=True, cwd=root, env=env, timeout=timeout_s)
        except subprocess.TimeoutExpired as e:
            raise PoselectrError(f"the emulated {target} run of {model} took over {timeout_s:.0f} s; "
                                 f"use fewer crops (--limit)") from e
        if res.returncode != 0:
            raise PoselectrError(f"the emulated {target} run of {model} failed:\n{res.stderr.strip()[-2000:]}")
        facts = json.loads(res.stdout.strip().splitlines()[-1])
        return np.load(out)["outputs"], facts


class ReplayPredictor:
    """A predictor (images, obj_index, geometry) -> outputs that hands out precomputed outputs in order.

    The emulated run happens once for all crops (starting the emulated interpreter costs seconds);
    the evaluation code then asks for batch after batch, in the same order, as from a session.
    Each call checks that it is handed the crops the outputs were computed for.
    """

    def __init__(self, images: np.ndarray, outputs: np.ndarray) -> None:
        self.images, self.outputs, self.at = images, outputs, 0

    def __call__(self, images: np.ndarray, obj_index: np.ndarray, geometry: np.ndarray | None = None) -> np.ndarray:
        n = len(images)
        if self.at + n > len(self.outputs) or not np.array_equal(images, self.images[self.at:self.at + n]):
            raise PoselectrError("the replayed crops differ from those the emulated run saw")
        out = self.outputs[self.at:self.at + n]
        self.at += n
        return out
