"""Which object is where, per frame: boxes files and ``--box`` arguments.

A boxes file is JSON mapping a frame index (as a string) or ``"*"`` (every frame without its own
entry) to a list of detections::

    {"*":  [{"obj_id": 1, "bbox": [100, 80, 64, 64]}],
     "12": [{"obj_id": 1, "bbox": [110, 82, 60, 66], "score": 0.9},
            {"obj_id": 5, "bbox": [300, 200, 90, 70]}]}

``bbox`` is (x, y, w, h) [px] in the frame, top-left corner and size; ``score`` is optional.
A frame with no entry and no ``"*"`` has no detections, hence no poses.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

from runtime.errors import PoselectrError
from runtime.postprocess import Detection


class BoxesError(PoselectrError, ValueError):
    """A boxes file or ``--box`` argument that cannot be read."""


def _detection(entry: object, where: str) -> Detection:
    if not isinstance(entry, dict):
        raise BoxesError(f"{where}: a detection is an object {{\"obj_id\": ..., \"bbox\": [x, y, w, h]}}")
    missing = {"obj_id", "bbox"} - entry.keys()
    if missing:
        raise BoxesError(f"{where}: detection lacks {', '.join(sorted(missing))}")
    obj_id, bbox = entry["obj_id"], entry["bbox"]
    if isinstance(obj_id, bool) or not isinstance(obj_id, int):
        raise BoxesError(f"{where}: obj_id must be an integer, got {obj_id!r}")
    if (
        not isinstance(bbox, list)
        or len(bbox) != 4
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in bbox)
        or not all(math.isfinite(v) for v in bbox)
    ):
        raise BoxesError(f"{where}: bbox must be 4 finite numbers [x, y, w, h] in pixels, got {bbox!r}")
    score = entry.get("score", 1.0)
    if isinstance(score, bool) or not isinstance(score, (int, float)) or not math.isfinite(score):
        raise BoxesError(f"{where}: score must be a finite number, got {score!r}")
    return Detection(obj_id, tuple(float(v) for v in bbox), float(score))


class BoxSchedule:
    """Detections per frame index, with a default for frames not listed.

    Args:
        per_frame: frame index -> detections.
        default: detections for every other frame (None: no detections there).
    """

    def __init__(
        self, per_frame: dict[int, list[Detection]], default: list[Detection] | None = None
    ) -> None:
        self.per_frame = per_frame
        self.default = default

    def for_frame(self, index: int) -> list[Detection]:
        """The detections for frame `index` (possibly empty)."""
        if index in self.per_frame:
            return self.per_frame[index]
        return list(self.default) if self.default is not None else []

    @property
    def obj_ids(self) -> set[int]:
        """Every object id named anywhere."""
        ids = {d.obj_id for dets in self.per_frame.values() for d in dets}
        return ids | {d.obj_id for d in self.default or []}

    @staticmethod
    def load(path: str | Path) -> BoxSchedule:
        """Read a boxes JSON file (see the module docstring)."""
        path = Path(path)
        if not path.is_file():
            raise BoxesError(f"boxes file {path} does not exist")
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise BoxesError(f"boxes file {path} is not valid JSON: {e}") from None
        if not isinstance(doc, dict):
            raise BoxesError(
                f"boxes file {path} must map frame indices (or \"*\") to lists of detections"
            )
        per_frame: dict[int, list[Detection]] = {}
        default = None
        for key, entries in doc.items():
            if not isinstance(entries, list):
                raise BoxesError(f"{path}, frame {key!r}: expected a list of detections")
            dets = [_detection(e, f"{path}, frame {key!r}, item {i}") for i, e in enumerate(entries)]
            if key == "*":
                default = dets
            elif key.isascii() and key.isdigit():  # "²" is a digit to str.isdigit, not to int()
                per_frame[int(key)] = dets
            else:
                raise BoxesError(f"{path}: key {key!r} is neither a frame index nor \"*\"")
        return BoxSchedule(per_frame, default)

    @staticmethod
    def from_args(args: Sequence[str]) -> BoxSchedule:
        """Detections for every frame from ``OBJ_ID,x,y,w,h`` strings."""
        return BoxSchedule({}, [parse_box_arg(a) for a in args])


def parse_box_arg(text: str) -> Detection:
    """``"OBJ_ID,x,y,w,h"`` -> Detection (box in pixels)."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 5:
        raise BoxesError(f"--box takes OBJ_ID,x,y,w,h (pixels), got {text!r}")
    try:
        obj_id = int(parts[0])
        box = tuple(float(p) for p in parts[1:])
    except ValueError:
        raise BoxesError(f"--box takes OBJ_ID,x,y,w,h with numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in box):
        raise BoxesError(f"--box values must be finite, got {text!r}")
    return Detection(obj_id, box)
