"""Command modules of camera calibration: `calibrate`."""
