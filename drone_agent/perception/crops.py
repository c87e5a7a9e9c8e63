"""Fixed-size crops of the feature map F_t around expanded square boxes (DESIGN §4, ActivityNet).

Boxes are in the pixels of the image the detector saw (its input, after resizing); the feature
map has ``stride`` input pixels per cell, so feature cell j covers input pixels
[j * stride, (j + 1) * stride). Sampling is bilinear through ``F.grid_sample`` with
``align_corners=False``: differentiable with respect to the features, batched over boxes (each
box names the batch item it belongs to), zero outside the map, and exportable to ONNX
(GridSample, opset >= 16).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from common.errors import ConfigError


def expand_square(xyxy: Tensor, alpha_e: float) -> Tensor:
    """Square boxes (N, 4) with the same centre and side ceil(alpha_e * max(w, h)).

    alpha_e >= 1 adds context around the person without distorting the aspect ratio.
    """
    if alpha_e < 1.0:
        raise ConfigError(f"expected alpha_e >= 1, got {alpha_e}")
    cx = (xyxy[:, 0] + xyxy[:, 2]) * 0.5
    cy = (xyxy[:, 1] + xyxy[:, 3]) * 0.5
    wh = torch.maximum(xyxy[:, 2] - xyxy[:, 0], xyxy[:, 3] - xyxy[:, 1])
    half = torch.ceil(alpha_e * wh.clamp(min=1.0)) * 0.5
    return torch.stack([cx - half, cy - half, cx + half, cy + half], dim=1)


def cell_centres(square_xyxy: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """Input-pixel centres of the size x size crop cells: x (N, 1, size), y (N, size, 1)."""
    t = (torch.arange(size, dtype=square_xyxy.dtype, device=square_xyxy.device) + 0.5) / size
    x0, y0, x1, y1 = (square_xyxy[:, k : k + 1] for k in range(4))
    xs = x0 + (x1 - x0) * t  # (N, size)
    ys = y0 + (y1 - y0) * t
    return xs[:, None, :], ys[:, :, None]


def crop_features(features: Tensor, square_xyxy: Tensor, batch_idx: Tensor, stride: int, size: int) -> Tensor:
    """Bilinear crops (N, C, size, size) of features (B, C, h, w) over square_xyxy (N, 4).

    square_xyxy are input pixels (use ``expand_square`` first); batch_idx (N,) int64 says which
    item of the batch each box belongs to. Cells outside the feature map read zero.
    """
    if features.dim() != 4:
        raise ConfigError(f"expected features (B, C, h, w), got shape {tuple(features.shape)}")
    if square_xyxy.dim() != 2 or square_xyxy.shape[1] != 4:
        raise ConfigError(f"expected boxes (N, 4), got shape {tuple(square_xyxy.shape)}")
    b, c, h, w = features.shape
    n = square_xyxy.shape[0]
    if n == 0:
        return features.new_zeros((0, c, size, size))
    xs, ys = cell_centres(square_xyxy.to(features.dtype), size)
    # input pixel x -> normalised coordinate: -1 is the left edge of cell 0, +1 the right edge of cell w-1
    gx = (xs * (2.0 / (w * stride)) - 1.0).expand(n, size, size)
    gy = (ys * (2.0 / (h * stride)) - 1.0).expand(n, size, size)
    grid = torch.stack([gx, gy], dim=-1).reshape(1, n * size, size, 2).expand(b, n * size, size, 2)
    sampled = F.grid_sample(features, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    # (B, C, N*size, size) -> (B, N, C, size, size); keep each box's own batch item
    sampled = sampled.reshape(b, c, n, size, size).permute(0, 2, 1, 3, 4)
    return sampled[batch_idx, torch.arange(n, device=features.device)]
