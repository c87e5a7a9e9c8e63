"""Ground-truth S and R maps by the paper's equations (DESIGN.md section 4), at the map stride.

Map cell (ix, iy) stands for the point at its centre, (ix + 0.5, iy + 0.5) in map units (one unit
= ``stride`` input pixels); a box (x0, y0, x1, y1) in input pixels is divided by the stride.

- S = 1 on every cell whose centre lies inside a box (x0 <= cx < x1, y0 <= cy < y1). A box so
  small that no cell centre falls inside it still owns the one cell that holds its centre, so
  every person leaves at least one cell (tiny people: 6 px tall at stride 4 is 1.5 cells).
- Inside a box, alpha = diagonal, theta = atan((y1 - y0) / (x1 - x0)):
  r0 = ((x1 - ix) cos theta + (y1 - iy) sin theta) / alpha,
  r1 = ((ix - x0) cos theta + (iy - y0) sin theta) / alpha, so r0 + r1 = 1. R = 0 outside.
  (ix, iy) is the cell centre, clamped into the box for the fallback cell of a tiny box.
- Overlaps: the SMALLER box (by area) owns a cell. Boxes are painted largest first, so a
  smaller one overwrites, which keeps a person standing in front of a larger one findable.
"""

from __future__ import annotations

import numpy as np


def encode_targets(boxes_px: np.ndarray, map_hw: tuple[int, int], stride: int) -> tuple[np.ndarray, np.ndarray]:
    """(seg (h, w) float32 in {0, 1}, reg (2, h, w) float32) for boxes (N, 4) in input pixels."""
    seg, reg, _ = encode_targets_weighted(boxes_px, map_hw, stride)
    return seg, reg


def encode_targets_weighted(boxes_px: np.ndarray, map_hw: tuple[int, int], stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(seg, reg, weight): as ``encode_targets``, plus weight (h, w) float32: 1 / (cells the person
    owns) on each person's cells, 0 elsewhere, so every person's cells sum to 1 whatever its size
    (the person-balanced S loss, losses.balanced_bce_loss)."""
    h, w = map_hw
    seg = np.zeros((h, w), np.float32)
    reg = np.zeros((2, h, w), np.float32)
    owner = np.full((h, w), -1, np.int64)
    boxes = np.asarray(boxes_px, np.float64).reshape(-1, 4) / float(stride)
    boxes = boxes[(boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])]
    if len(boxes) == 0:
        return seg, reg, seg.copy()
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    for k, (x0, y0, x1, y1) in enumerate(boxes[np.argsort(-area, kind="stable")]):
        # cells whose centre c = i + 0.5 satisfies x0 <= c < x1  <=>  ceil(x0 - 0.5) <= i < ceil(x1 - 0.5)
        ix0, ix1 = max(int(np.ceil(x0 - 0.5)), 0), min(int(np.ceil(x1 - 0.5)), w)
        iy0, iy1 = max(int(np.ceil(y0 - 0.5)), 0), min(int(np.ceil(y1 - 0.5)), h)
        if ix1 <= ix0 or iy1 <= iy0:  # no centre inside: the cell holding the box centre
            cx, cy = int(np.floor((x0 + x1) / 2)), int(np.floor((y0 + y1) / 2))
            if not (0 <= cx < w and 0 <= cy < h):
                continue
            ix0, ix1, iy0, iy1 = cx, cx + 1, cy, cy + 1
        px = np.clip(np.arange(ix0, ix1) + 0.5, x0, x1)[None, :]
        py = np.clip(np.arange(iy0, iy1) + 0.5, y0, y1)[:, None]
        alpha = float(np.hypot(x1 - x0, y1 - y0))
        theta = np.arctan((y1 - y0) / (x1 - x0))
        cos_t, sin_t = np.cos(theta), np.sin(theta)
        seg[iy0:iy1, ix0:ix1] = 1.0
        owner[iy0:iy1, ix0:ix1] = k
        reg[0, iy0:iy1, ix0:ix1] = ((x1 - px) * cos_t + (y1 - py) * sin_t) / alpha
        reg[1, iy0:iy1, ix0:ix1] = ((px - x0) * cos_t + (py - y0) * sin_t) / alpha
    cells = np.bincount(owner[owner >= 0], minlength=len(boxes)).astype(np.float32)
    weight = np.where(owner >= 0, 1.0 / np.maximum(cells[np.maximum(owner, 0)], 1.0), 0.0).astype(np.float32)
    return seg, reg, weight
