"""`python -m runtime.batch_infer`: run an exported model over saved crops, outputs to a file.

The smallest torch-free entry point to the deployed session: it reads preprocessed crops from an
.npz file (``images`` (N, 3, S, S) float32, ``obj_index`` (N,) int64, and ``geometry`` (N, 3)
float32 for a model that reads the crops' geometry), runs them through
`runtime.session.PoseSession` in batches, and writes ``outputs`` (N, 12) float32 to another .npz.
The cross-platform parity check runs it under an emulated aarch64 interpreter on crops the host
cut, so the two platforms' kernels see exactly the same numbers and nothing else differs.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def infer_file(model: Path, inputs: Path, out: Path, threads: int = 1, batch: int = 16) -> dict:
    """Run `model` on the crops in `inputs`; write `out`. Returns timing and platform facts."""
    import platform

    import onnxruntime

    from runtime.errors import PoselectrError
    from runtime.session import PoseSession

    try:
        data = np.load(inputs)
        images, obj_index = data["images"], data["obj_index"]
        geometry = data["geometry"] if "geometry" in data.files else None
    except (OSError, KeyError, ValueError) as e:
        raise PoselectrError(f"{inputs}: expected an .npz with images and obj_index ({e})") from e
    sess = PoseSession(model, threads=threads)
    t0 = time.perf_counter()
    outputs = [sess.infer(images[i:i + batch], obj_index[i:i + batch],
                          None if geometry is None else geometry[i:i + batch]) for i in range(0, len(images), batch)]
    seconds = time.perf_counter() - t0
    result = np.concatenate(outputs) if outputs else np.zeros((0, 12), np.float32)
    tmp = out.with_name(out.name + ".tmp.npz")
    np.savez(tmp, outputs=result)
    tmp.replace(out)
    return {"machine": platform.machine(), "onnxruntime": onnxruntime.__version__, "n": len(result),
            "seconds": seconds}


def main(argv: list[str] | None = None) -> int:
    import json

    from runtime.errors import PoselectrError

    p = argparse.ArgumentParser(prog="python -m runtime.batch_infer", description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True, type=Path)
    p.add_argument("--inputs", required=True, type=Path, help=".npz with images and obj_index")
    p.add_argument("--out", required=True, type=Path, help=".npz to write outputs to")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--batch", type=int, default=16)
    args = p.parse_args(argv)
    try:
        print(json.dumps(infer_file(args.model, args.inputs, args.out, args.threads, args.batch)))
    except PoselectrError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
