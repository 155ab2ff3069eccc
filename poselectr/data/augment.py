"""Photometric augmentation of object crops for training (numpy + OpenCV, no torch).

It runs on the small crop, never on the full frame, so it costs well under a millisecond at
128x128. Geometry is not augmented here: the crop box jitter in the dataset is the geometric
augmentation, and it keeps the pose labels exact (a flip or rotation of the crop would not).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# Rec. 601 luma weights for RGB, as torchvision's rgb_to_grayscale.
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


@dataclass(frozen=True)
class ColorAugment:
    """Random colour jitter, blur and noise.

    Attributes:
        brightness: factor drawn from [1 - b, 1 + b].
        contrast: factor drawn from [1 - c, 1 + c], about the mean luma.
        saturation: factor drawn from [1 - s, 1 + s], about each pixel's luma.
        hue: shift drawn from [-h, h], as a fraction of the colour circle.
        blur_prob: chance of a Gaussian blur.
        blur_sigma: (lo, hi) blur sigma [px of the crop].
        noise_prob: chance of additive Gaussian noise.
        noise_std: (lo, hi) noise standard deviation [fraction of full scale].
    """

    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    hue: float = 0.03
    blur_prob: float = 0.3
    blur_sigma: tuple[float, float] = (0.3, 1.5)
    noise_prob: float = 0.5
    noise_std: tuple[float, float] = (0.0, 0.03)

    def __call__(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Augment one image.

        Args:
            img: (H, W, 3) RGB, float32 in [0, 1] or uint8.
            rng: random generator.

        Returns:
            (H, W, 3) float32 RGB in [0, 1].
        """
        x = img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32, copy=True)
        if self.hue > 0:
            shift = rng.uniform(-self.hue, self.hue) * 360.0
            hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)  # float input: H in [0, 360)
            hsv[..., 0] = np.mod(hsv[..., 0] + shift, 360.0)
            x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
        if self.brightness > 0:
            x *= rng.uniform(1 - self.brightness, 1 + self.brightness)
        if self.contrast > 0:
            mean = float((x @ _LUMA).mean())
            c = rng.uniform(1 - self.contrast, 1 + self.contrast)
            x = (x - mean) * c + mean
        if self.saturation > 0:
            gray = (x @ _LUMA)[..., None]
            s = rng.uniform(1 - self.saturation, 1 + self.saturation)
            x = (x - gray) * s + gray
        if self.blur_prob > 0 and rng.random() < self.blur_prob:
            x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(*self.blur_sigma)))
        if self.noise_prob > 0 and rng.random() < self.noise_prob:
            x = x + rng.standard_normal(size=x.shape, dtype=np.float32) * np.float32(rng.uniform(*self.noise_std))
        return np.clip(x, 0.0, 1.0, out=x)
