"""Boxes files (`runtime.boxes`): frame indices and "*" in, detections out; anything else named."""

from __future__ import annotations

import json

import pytest

from runtime.boxes import BoxesError, BoxSchedule

DET = {"obj_id": 1, "bbox": [10, 20, 30, 40]}


def test_frames_and_the_default(tmp_path):
    path = tmp_path / "boxes.json"
    path.write_text(json.dumps({"0": [DET], "*": [{**DET, "obj_id": 2, "score": 0.5}]}))
    s = BoxSchedule.load(path)
    assert [d.obj_id for d in s.for_frame(0)] == [1]
    assert [(d.obj_id, d.score) for d in s.for_frame(7)] == [(2, 0.5)]
    assert s.for_frame(0)[0].box == (10.0, 20.0, 30.0, 40.0) and s.obj_ids == {1, 2}


@pytest.mark.parametrize("key", ["²", "-1", "1.5", "first", "٣"])
def test_keys_that_are_not_frame_indices_are_named(tmp_path, key):
    path = tmp_path / "boxes.json"
    path.write_text(json.dumps({key: [DET]}), encoding="utf-8")
    with pytest.raises(BoxesError, match="is neither a frame index nor"):
        BoxSchedule.load(path)
