"""Colour signatures of a tracked object: did its crop start showing something else?

A track whose box slid onto another object follows that object (the network, told which object
to expect, answers for whatever the crop shows). With two tracked objects the tracker sees two
poses in one place (`TrackerConfig.min_separation`); with one tracked object in clutter only the
pixels can tell. The signature is a histogram of the centre of the object's box: hue x
saturation bins for coloured pixels, brightness bins for grey ones (a silver can, a white glue
bottle), so a change of light level moves it less than a change of object. Distances are
Hellinger distances in [0, 1] (0: the same histogram; 1: no bin in common).
"""

from __future__ import annotations

import cv2
import numpy as np

HUE_BINS, SAT_BINS, GREY_BINS = 12, 3, 4
MIN_SATURATION = 48  # of 255: below it a pixel's hue is noise, and it counts by brightness


def colour_signature(image: np.ndarray, centre: tuple[float, float], side: float,
                     inner: float = 0.5) -> np.ndarray | None:
    """Normalised colour histogram of the square of side `inner` x `side` around `centre`.

    Args:
        image: (H, W, 3) uint8 BGR frame.
        centre: (u, v) [px] the object's box centre; side: its box side [px].
        inner: the fraction of the box to read (its centre shows the object, its rim background).

    Returns:
        (HUE_BINS * SAT_BINS + GREY_BINS,) float64 summing to 1, or None when the square holds no
        pixel of the frame.
    """
    h, w = image.shape[:2]
    half = 0.5 * inner * side
    x0, x1 = max(int(round(centre[0] - half)), 0), min(int(round(centre[0] + half)), w)
    y0, y1 = max(int(round(centre[1] - half)), 0), min(int(round(centre[1] + half)), h)
    if x1 <= x0 or y1 <= y0:
        return None
    hsv = cv2.cvtColor(np.ascontiguousarray(image[y0:y1, x0:x1]), cv2.COLOR_BGR2HSV).reshape(-1, 3)
    hue, sat, val = (hsv[:, i].astype(np.int64) for i in range(3))
    coloured = sat >= MIN_SATURATION
    # OpenCV's 8-bit hue runs 0..179
    cbin = (hue * HUE_BINS // 180) * SAT_BINS + (sat - MIN_SATURATION) * SAT_BINS // (256 - MIN_SATURATION)
    gbin = HUE_BINS * SAT_BINS + val * GREY_BINS // 256
    hist = np.bincount(np.where(coloured, cbin, gbin), minlength=HUE_BINS * SAT_BINS + GREY_BINS)
    return hist / hist.sum()


def signature_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Hellinger distance in [0, 1] between two signatures of `colour_signature`."""
    return float(np.sqrt(max(0.0, 1.0 - float(np.sum(np.sqrt(a * b))))))
