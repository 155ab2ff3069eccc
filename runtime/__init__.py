"""Torch-free deployment runtime: frames in, poses out (numpy, opencv, onnxruntime only)."""
