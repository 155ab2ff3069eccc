"""Rerun's memory alone: `RerunLogger` saving soak-like frames with no pipeline, RSS sampled.

    python -m benchmarks.rerun_memory [--frames 4600] [--fps 25] [--segment-every 0]

Logs what the soak logs per frame (a 640x480 JPEG at most 10/s, 3 objects x 2 tracks of
Transform3D, Boxes3D, Arrows3D and 2D box strips, the stage latencies and the box-corner ADD) to
a temporary `save:` file at `--fps`, and prints RSS [MB] every 500 frames. `--segment-every N`
closes the recording and opens a new file every N frames, to see whether closing gives the
memory back. The reproducer for the residual growth in docs/RELIABILITY.md ("What is left"):
with the pipeline gone, what still grows is the Rerun SDK's.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from benchmarks.soak import rss_mb
from runtime.metadata import ObjectInfo
from runtime.postprocess import Pose
from viz.rerun_log import RerunLogger

K = np.array([[520.0, 0.0, 320.0], [0.0, 520.0, 240.0], [0.0, 0.0, 1.0]])
OBJECTS = [ObjectInfo(i + 1, f"obj{i + 1}", 0.1, False, (-0.05,) * 3, (0.1,) * 3) for i in range(3)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=4600)
    p.add_argument("--fps", type=float, default=25.0, help="frames logged per second (paced)")
    p.add_argument("--segment-every", type=int, default=0, help="new recording file every N frames")
    a = p.parse_args(argv)
    if a.frames < 1 or a.fps <= 0 or a.segment_every < 0:
        p.error("--frames >= 1, --fps > 0 and --segment-every >= 0 are needed")
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur((rng.random((480, 640, 3)) * 255).astype(np.uint8), (31, 31), 0)
    samples = []
    with tempfile.TemporaryDirectory(prefix="rerun-memory-") as tmp:
        segment = 0
        log = RerunLogger(f"save:{Path(tmp) / 'seg0.rrd'}", max_fps=10)
        t0 = time.perf_counter()
        for i in range(a.frames):
            R = cv2.Rodrigues(np.array([0.1 * np.sin(i / 30), 0.2, 0.01 * i]))[0]
            poses = [Pose(o.obj_id, o.name, R, np.array([0.05 * k, 0.0, 0.6 + 0.001 * (i % 100)]),
                          None, (0.0, 0.0, 1.0), 0.9) for k, o in enumerate(OBJECTS)]
            log.log_frame(i, np.roll(base, i, 1), K, poses, OBJECTS,
                          {"preprocess": 1.0, "inference": 3.0, "postprocess": 0.5},
                          gt_poses=poses, track="onnx_fp32")
            if a.segment_every and i and i % a.segment_every == 0:
                log.close()
                segment += 1
                log = RerunLogger(f"save:{Path(tmp) / f'seg{segment}.rrd'}", max_fps=10)
            if i % 500 == 0:
                samples.append((i, rss_mb(), time.perf_counter() - t0))
                print(f"  {i:6d} frames  RSS {samples[-1][1]:7.1f} MB  {samples[-1][2]:6.0f} s",
                      flush=True)
            wait = (i + 1) / a.fps - (time.perf_counter() - t0)
            if wait > 0:
                time.sleep(wait)
        log.close()
    (f0, r0, s0), (f1, r1, s1) = samples[1 if len(samples) > 2 else 0], samples[-1]
    if s1 > s0:
        print(f"after frame {f0}: {r1 - r0:+.1f} MB over {f1 - f0} frames, "
              f"{(r1 - r0) / (s1 - s0):.3f} MB/s, {1000 * (r1 - r0) / max(f1 - f0, 1):.2f} MB per 1000 frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
