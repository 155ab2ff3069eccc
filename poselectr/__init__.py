"""PoseLecTr: 6D object pose estimation with Legendre graph convolution and sparse attention.

Importing this package must stay cheap and torch-free; the torch side lives in submodules.
"""

__version__ = "0.1.0"
