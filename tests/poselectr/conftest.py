"""A tiny synthetic BOP dataset shared by the data and synth tests (rendered once per session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from poselectr.synth.generate import SplitSpec, SynthConfig, generate, scaled_linemod_k
from poselectr.synth.objects import builtin_objects
from poselectr.synth.scenes import SceneParams

TINY_OBJECTS = ["can", "block"]  # one continuous-symmetric object, one without symmetry


def tiny_config(seed: int = 7) -> SynthConfig:
    """2 objects, 6 train + 2 test images at 160x120, occluders often, 3 images per scene."""
    return SynthConfig(
        width=160,
        height=120,
        K=scaled_linemod_k(160, 120),
        splits=(SplitSpec("train", 6, 2), SplitSpec("test", 2, 2)),
        images_per_scene=3,
        seed=seed,
        scene=SceneParams(occluder_prob=0.5),
    )


@pytest.fixture(scope="session")
def make_tiny_config():
    """`tiny_config` as a fixture: test modules cannot import conftest under importlib mode."""
    return tiny_config


@pytest.fixture(scope="session")
def tiny_models():
    return builtin_objects(TINY_OBJECTS)


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory, tiny_models) -> Path:
    root = tmp_path_factory.mktemp("tiny_bop")
    generate(root, tiny_models, tiny_config(), workers=1, progress=False)
    return root
