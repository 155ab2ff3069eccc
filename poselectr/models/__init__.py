"""Networks: the ResNet backbone, the pose head and PoseLecTr itself."""

from poselectr.models.poselectr import PoseLecTr, build_model

__all__ = ["PoseLecTr", "build_model"]
