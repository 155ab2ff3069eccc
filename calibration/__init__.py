"""Camera calibration (checkerboard intrinsics, `poselectr calibrate`) and the int8 calibration set.

numpy + opencv only, like the runtime it builds on: `checkerboard`, `cli`, `calib_set`.
"""
