"""The camera's own motion between frames: the global image shift by phase correlation (numpy + OpenCV,
no torch: the on-board runtime and ActivityNet's training both use it)."""

from __future__ import annotations

import cv2
import numpy as np

from common.errors import ConfigError


class GlobalShift:
    """Global translation (dx, dy) of an image sequence between consecutive frames, in the
    pixels of the images given, by phase correlation (cv2.phaseCorrelate, Hann window) on a
    grey copy downscaled by an integer factor to at most ``max_width`` pixels: a static ground
    point at p moves to p + (dx, dy). Zeros for the first frame and whenever the image size
    changes. About 0.5 ms a 960 x 544 frame (made grey before it is shrunk: the other way round
    took 1.2 ms)."""

    def __init__(self, max_width: int = 240):
        if max_width < 16:
            raise ConfigError(f"expected max_width >= 16, got {max_width}")
        self.max_width = max_width
        self._prev: np.ndarray | None = None
        self._window: np.ndarray | None = None

    def reset(self) -> None:
        self._prev = None

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """image: (H, W) or (H, W, 3) BGR (RGB does as well), uint8 or float; returns (2,) float64."""
        img = np.asarray(image)
        if img.ndim == 3:
            img = cv2.cvtColor(img if img.dtype in (np.uint8, np.float32) else img.astype(np.float32), cv2.COLOR_BGR2GRAY)
        h, w = img.shape[:2]
        factor = -(-w // self.max_width)
        size = (max(w // factor, 8), max(h // factor, 8))
        small = cv2.resize(img, size, interpolation=cv2.INTER_AREA).astype(np.float32)
        prev, self._prev = self._prev, small
        if prev is None or prev.shape != small.shape:
            self._window = cv2.createHanningWindow(size, cv2.CV_32F)
            return np.zeros(2)
        (dx, dy), _ = cv2.phaseCorrelate(prev, small, self._window)
        return np.array([dx * w / size[0], dy * h / size[1]])
