"""The attention channel A of ActivityNet (DESIGN §4), on the same grid as the feature crop.

A is 1 inside the original (unexpanded) box and, outside it, a Gaussian around the box centre
b_c: exp(-0.5 (i - b_c)^T Sigma^-1 (i - b_c)), evaluated at the centre i of every crop cell.
Sigma is diagonal and scales with the box: Sigma = diag((s_x w)^2, (s_y h)^2), with
(s_x, s_y) = ``sigma_scale``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from common.errors import ConfigError
from drone_agent.perception.crops import cell_centres


def attention_map(xyxy: Tensor, square_xyxy: Tensor, size: int, sigma_scale: tuple[float, float] = (0.5, 0.5)) -> Tensor:
    """Attention maps (N, 1, size, size) of boxes xyxy (N, 4) on the grids of square_xyxy (N, 4)."""
    sx, sy = sigma_scale
    if sx <= 0 or sy <= 0:
        raise ConfigError(f"expected positive sigma_scale, got {sigma_scale}")
    xs, ys = cell_centres(square_xyxy, size)  # (N, 1, S), (N, S, 1)
    x0, y0, x1, y1 = (xyxy[:, k, None, None] for k in range(4))
    cx, cy = (x0 + x1) * 0.5, (y0 + y1) * 0.5
    sig_x = (x1 - x0).clamp(min=1.0) * sx
    sig_y = (y1 - y0).clamp(min=1.0) * sy
    gauss = torch.exp(-0.5 * (((xs - cx) / sig_x) ** 2 + ((ys - cy) / sig_y) ** 2))
    inside = ((xs >= x0) & (xs <= x1)) & ((ys >= y0) & (ys <= y1))
    return torch.where(inside, torch.ones_like(gauss), gauss)[:, None]
