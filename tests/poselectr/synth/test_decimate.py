"""Decimated training meshes: far fewer faces, the same silhouette and colours on screen."""

from __future__ import annotations

import numpy as np
import pytest

from poselectr.synth.decimate import decimate
from poselectr.synth.objects import builtin_object
from poselectr.synth.render import Light, Placement, Renderer
from poselectr.synth.scenes import random_rotation
from runtime.errors import PoselectrError


def test_a_decimated_mesh_renders_like_the_full_one() -> None:
    mug = builtin_object("mug")  # 10k faces, with a handle: thin parts are what decimation erodes
    small = decimate(mug, 4000)
    assert 3500 <= len(small.faces) <= 4000 < len(mug.faces)
    assert small.name == mug.name and small.symmetries_continuous == mug.symmetries_continuous
    np.testing.assert_allclose(small.vertices.min(0), mug.vertices.min(0), atol=1e-3)  # [m]
    np.testing.assert_allclose(small.vertices.max(0), mug.vertices.max(0), atol=1e-3)
    r = Renderer([mug, small], 320, 240)
    K = np.array([[300.0, 0, 160.0], [0, 300.0, 120.0], [0, 0, 1]])
    bg = np.zeros((240, 320, 3), np.uint8)
    rng = np.random.default_rng(0)
    for _ in range(3):  # the mug fills ~150 px at 0.35 m: as close as training scenes come
        R, t = random_rotation(rng), np.array([0.0, 0.0, 0.35])
        full = r.render(K, [Placement(0, R, t)], bg, Light(), [1])
        dec = r.render(K, [Placement(1, R, t)], bg, Light(), [1])
        a, b = full.ids > 0, dec.ids > 0
        assert (a & b).sum() / (a | b).sum() > 0.99
        both = a & b
        diff = np.abs(full.rgb[both].astype(int) - dec.rgb[both].astype(int)).mean()
        assert diff < 8  # mean |colour difference| per channel, of 255 (training's brightness jitter alone is +-30%)
    r.release()


def test_small_meshes_come_back_unchanged_and_bad_budgets_are_refused() -> None:
    cone = builtin_object("cone")
    assert decimate(cone, len(cone.faces)) is cone
    with pytest.raises(PoselectrError, match="at least 4 faces"):
        decimate(cone, 3)
