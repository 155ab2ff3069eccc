"""Camera calibration: checkerboard intrinsics (`checkerboard`) and `poselectr calibrate`.

numpy + opencv only, like the runtime it builds on.
"""
