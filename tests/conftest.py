"""Fixtures shared across stages: a small rendered BOP dataset (generated, never downloaded)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def small_bop(tmp_path_factory):
    """3 objects (one symmetric), 4 train scenes x 6 images, 1 test scene of 6, at 320x240."""
    from poselectr.synth.generate import SplitSpec, SynthConfig, generate, scaled_linemod_k
    from poselectr.synth.objects import builtin_objects

    root = tmp_path_factory.mktemp("small_bop")
    cfg = SynthConfig(width=320, height=240, K=scaled_linemod_k(320, 240),
                      splits=(SplitSpec("train", 24, 2), SplitSpec("test", 6, 2)),
                      images_per_scene=6, seed=3)
    generate(root, builtin_objects(["block", "can", "ell"]), cfg, workers=1, progress=False)
    return root
