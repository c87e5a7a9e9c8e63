"""The one detections container that flows from the detector to reports and evaluation."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _empty(shape: tuple[int, ...], dtype) -> np.ndarray:
    return np.zeros(shape, dtype=dtype)


@dataclass(frozen=True)
class Detections:
    """People found in one frame, in that frame's pixel coordinates.

    xyxy: (N, 4) float32 boxes x0, y0, x1, y1.
    conf: (N,) float32 in [0, 1].
    track: (N,) int64 track ids, -1 where no tracker ran / not yet confirmed.
    primary_p: (N, len(PRIMARY)) float32 probabilities, or None when no action model ran.
    secondary_p: (N, len(SECONDARY) + 1) float32 probabilities (last = "none"), or None.
    """

    xyxy: np.ndarray = field(default_factory=lambda: _empty((0, 4), np.float32))
    conf: np.ndarray = field(default_factory=lambda: _empty((0,), np.float32))
    track: np.ndarray | None = None
    primary_p: np.ndarray | None = None
    secondary_p: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.xyxy)
        if self.xyxy.shape != (n, 4) or self.conf.shape != (n,):
            raise ValueError(f"expected xyxy (N, 4) and conf (N,), got {self.xyxy.shape} and {self.conf.shape}")
        if self.track is None:
            object.__setattr__(self, "track", np.full((n,), -1, dtype=np.int64))
        for name in ("track", "primary_p", "secondary_p"):
            arr = getattr(self, name)
            if arr is not None and len(arr) != n:
                raise ValueError(f"expected {name} of length {n}, got {len(arr)}")

    def __len__(self) -> int:
        return len(self.xyxy)

    def select(self, keep: np.ndarray) -> Detections:
        """The subset at indices (or boolean mask) keep."""
        pick = lambda a: None if a is None else a[keep]  # noqa: E731
        return Detections(self.xyxy[keep], self.conf[keep], pick(self.track), pick(self.primary_p), pick(self.secondary_p))


@dataclass(frozen=True)
class FrameActions:
    """ActivityRuntime output for one frame, rows = kept boxes (input pixels)."""

    xyxy: np.ndarray          # (K, 4) float32
    conf: np.ndarray          # (K,) float32 sigmoid of the confidence head (blended with the detector score: det_weight)
    track: np.ndarray         # (K,) int64, -1 while tentative
    primary_p: np.ndarray     # (K, n_primary) float32
    secondary_p: np.ndarray   # (K, n_secondary) float32
