"""The camera's own motion between frames: the global image shift by phase correlation (numpy + OpenCV,
no torch: the on-board runtime and ActivityNet's training both use it)."""

from __future__ import annotations

import cv2
import numpy as np

from common.errors import ConfigError


class GlobalShift:
    """Global translation (dx, dy) of an image sequence between consecutive frames, in the
    pixels of the images given, by phase correlation (cv2.phaseCorrelate, Hann window) on a
    copy downscaled by an integer factor to at most ``max_width`` pixels: a static ground
    point at p moves to p + (dx, dy). Zeros for the first frame and whenever the image size
    changes. About 1 ms at 240 x 136."""

    def __init__(self, max_width: int = 240):
        if max_width < 16:
            raise ConfigError(f"expected max_width >= 16, got {max_width}")
        self.max_width = max_width
        self._prev: np.ndarray | None = None
        self._window: np.ndarray | None = None

    def reset(self) -> None:
        self._prev = None

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """image: (H, W) or (H, W, 3) BGR/RGB, uint8 or float; returns (2,) float64."""
        img = np.asarray(image)
        h, w = img.shape[:2]
        factor = -(-w // self.max_width)
        size = (max(w // factor, 8), max(h // factor, 8))
        small = cv2.resize(img, size, interpolation=cv2.INTER_AREA).astype(np.float32)
        if small.ndim == 3:
            small = small.mean(axis=2)
        prev, self._prev = self._prev, small
        if prev is None or prev.shape != small.shape:
            self._window = cv2.createHanningWindow(size, cv2.CV_32F)
            return np.zeros(2)
        (dx, dy), _ = cv2.phaseCorrelate(prev, small, self._window)
        return np.array([dx * w / size[0], dy * h / size[1]])
